"""Where the relational blocks look: attention maps of any network, captured only when one is due.

A :class:`~rm_policy.nets.RelationalBlock` computes ``softmax_j(q(u_i)^T k(u_j))`` inside its forward and keeps
nothing. To draw a map, :func:`capture_inputs` registers a forward pre-hook on every relational block of a network
for the duration of one forward pass (the block's input ``u`` is kept); :func:`maps_from_inputs` then recomputes
one sample's map with ``RelationalBlock.attention(u)``. Outside that ``with`` block no hook is registered: the
normal forward path costs nothing.

:class:`AttentionPublisher` is what the nodes use: at ``hz`` maps per second at most, it draws the overlays of
``rm_policy.overlay`` and publishes them as ``sensor_msgs/Image`` (rgb8) on ``/rm/w{w}/attention/<net>/<block>``,
and only while someone subscribes to one of them.
Blocks are named ``block0``, ``block1``, ... in the network's order (the policy and value agent stacks have one,
the reward network two).
"""

from __future__ import annotations

import contextlib
import time
from collections.abc import Iterator, Mapping

import numpy as np
import torch
from torch import nn

from rm_msgs_py import qos
from rm_msgs_py.convert import frame_to_image
from rm_msgs_py.topics import Topics
from rm_policy.nets import RelationalBlock
from rm_policy.overlay import Query, attention_panels

NETS = ("policy", "value", "reward")
"""Networks that may hold relational blocks (the topic's ``<net>``)."""


def relational_blocks(module: nn.Module) -> dict[str, RelationalBlock]:
    """``{"block0": ..., "block1": ...}``: the relational blocks of ``module`` in module order (may be empty)."""
    found = [m for m in module.modules() if isinstance(m, RelationalBlock)]
    return {f"block{i}": m for i, m in enumerate(found)}


@contextlib.contextmanager
def capture_inputs(blocks: Mapping[str, RelationalBlock]) -> Iterator[dict[str, torch.Tensor]]:
    """Inside the ``with``: every forward of a block in ``blocks`` stores its input ``u (B, C, h, w)`` (detached)
    in the yielded dict under the block's name. The hooks are removed on exit."""
    got: dict[str, torch.Tensor] = {}
    handles = []
    for name, block in blocks.items():

        def hook(_module, args, name=name):
            got[name] = args[0].detach()

        handles.append(block.register_forward_pre_hook(hook))
    try:
        yield got
    finally:
        for h in handles:
            h.remove()


@torch.no_grad()
def maps_from_inputs(
    blocks: Mapping[str, RelationalBlock], inputs: Mapping[str, torch.Tensor], index: int = 0
) -> dict[str, tuple[np.ndarray, tuple[int, int]]]:
    """``{block: (attn (N, N) float32, grid (h, w))}`` of sample ``index`` of the captured inputs."""
    out = {}
    for name, u in inputs.items():
        block = blocks[name]
        u1 = u[index : index + 1].float()  # (1, C, h, w)
        was_training = block.training
        block.eval()  # spectral norm: no power iteration for a map
        try:
            attn = block.attention(u1)[0]  # (N, N)
        finally:
            block.train(was_training)
        out[name] = (attn.cpu().numpy().astype(np.float32), (int(u.shape[2]), int(u.shape[3])))
    return out


@torch.no_grad()
def attention_maps(
    module: nn.Module, x: torch.Tensor, index: int = 0
) -> dict[str, tuple[np.ndarray, tuple[int, int]]]:
    """One forward of ``module`` on ``x (B, C*k, 84, 84)`` with the blocks' inputs captured; the maps of sample
    ``index`` (an extra pass: for a network whose forward is not otherwise running)."""
    blocks = relational_blocks(module)
    if not blocks:
        return {}
    was_training = module.training
    module.eval()
    try:
        with capture_inputs(blocks) as inputs:
            module(x)
    finally:
        module.train(was_training)
    return maps_from_inputs(blocks, inputs, index)


def overlays(
    stack: np.ndarray,
    colors: int,
    maps: Mapping[str, tuple[np.ndarray, tuple[int, int]]],
    query: Query,
    scale: int,
) -> dict[str, np.ndarray]:
    """``{block: (84*scale, 2*84*scale, 3) uint8}``: :func:`rm_policy.overlay.attention_panels` of every map."""
    return {
        name: attention_panels(stack, colors, attn, grid, query, scale) for name, (attn, grid) in maps.items()
    }


class AttentionPublisher:
    """Publishes one network's attention overlays on ``/rm/w{w}/attention/<net>/<block>`` at ``hz`` at most.

    Args:
        node: the rclpy node that owns the publishers.
        worker: worker index (topic namespace).
        net: ``policy``, ``value`` or ``reward``.
        module: the network (its relational blocks are found once).
        hz: maps per second at most (> 0).
        query: the query position (``rm_policy.overlay.parse_query``).
        colors: channels per frame of the stacked states.
        scale: upscaling of the published images (nearest-neighbour).
    """

    def __init__(self, node, worker: int, net: str, module: nn.Module, hz: float, query: Query, colors: int,
                 scale: int) -> None:  # fmt: skip
        from sensor_msgs.msg import Image

        self.net, self.query, self.colors, self.scale = net, query, colors, scale
        self.period_s = 1.0 / float(hz)
        self.blocks = relational_blocks(module)
        topics = Topics(worker)
        self.topics = {name: topics.attention(net, name) for name in self.blocks}
        self._pubs = {name: node.create_publisher(Image, t, qos.VIEW) for name, t in self.topics.items()}
        self._next = 0.0
        self.published = 0

    def due(self) -> bool:
        """True (and the next map is scheduled) when a map is due now and someone subscribes to one of the topics;
        False for a network without blocks. Without a viewer nothing is computed."""
        now = time.monotonic()
        if not self.blocks or now < self._next:
            return False
        self._next = now + self.period_s
        return self.has_viewer()

    def has_viewer(self) -> bool:
        """Whether anyone subscribes to one of this network's attention topics."""
        return any(p.get_subscription_count() > 0 for p in self._pubs.values())

    def capture(self):
        """``with publisher.capture() as inputs: module(x)``: keep the blocks' inputs of that forward pass."""
        return capture_inputs(self.blocks)

    def publish(self, inputs: Mapping[str, torch.Tensor], stack: np.ndarray, index: int, stamp_ns: int,
                frame_id: str) -> None:  # fmt: skip
        """Draw sample ``index`` of the captured ``inputs`` over ``stack (C*k, H, W)`` (that sample's state) and
        publish one rgb8 image per block; ``header`` = the frame's stamp and tag."""

        maps = maps_from_inputs(self.blocks, inputs, index)
        for name, image in overlays(stack, self.colors, maps, self.query, self.scale).items():
            chw = np.transpose(image, (2, 0, 1))  # (3, H, W) for the rgb8 Image
            self._pubs[name].publish(frame_to_image(chw, stamp_ns, frame_id))
        self.published += 1
