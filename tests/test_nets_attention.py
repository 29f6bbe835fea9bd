"""Attention maps of the relational blocks (rm_policy.attention) and their overlays (rm_policy.overlay)."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from torch import nn

from rm_discriminator.core.reward_net import build_discriminator
from rm_msgs_py.errors import ConfigError
from rm_policy.attention import attention_maps, capture_inputs, relational_blocks
from rm_policy.nets import RelationalBlock
from rm_policy.overlay import (
    ALPHA,
    MARKER_RGB,
    Query,
    attention_panels,
    cell_box,
    parse_query,
    query_index,
    received_mass,
)
from rm_policy.variants import build_actor, build_critic

JET_LOW = np.array([0, 0, 128])  # cv2.COLORMAP_JET at level 0, as RGB
JET_HIGH = np.array([128, 0, 0])  # ... at level 255


def pixels(b: int = 2, c: int = 4) -> torch.Tensor:
    return torch.randint(
        0, 256, (b, c, 84, 84), generator=torch.Generator().manual_seed(0), dtype=torch.uint8
    )


def test_maps_of_every_network_have_the_block_grid_shapes_and_sum_to_one() -> None:
    torch.manual_seed(0)
    x = pixels()
    policy = attention_maps(build_actor("rm-nl-nl", 4, 3), x, index=1)
    value = attention_maps(build_critic("rm-l-nl", 4), x)
    reward = attention_maps(build_discriminator("rm-l-l", 4), x)
    assert {k: (a.shape, g) for k, (a, g) in policy.items()} == {"block0": ((441, 441), (21, 21))}
    assert {k: (a.shape, g) for k, (a, g) in value.items()} == {"block0": ((441, 441), (21, 21))}
    assert {k: (a.shape, g) for k, (a, g) in reward.items()} == {
        "block0": ((100, 100), (10, 10)),
        "block1": ((25, 25), (5, 5)),
    }
    for attn, _grid in [*policy.values(), *value.values(), *reward.values()]:
        assert attn.dtype == np.float32 and (attn >= 0).all()
        np.testing.assert_allclose(attn.sum(axis=1), 1.0, atol=1e-5)  # every query's map
        np.testing.assert_allclose(received_mass(attn).sum(), 1.0, atol=1e-5)  # the mass received
        assert attn.std() > 1e-4  # not trivially uniform
    assert attention_maps(build_actor("baseline", 4, 3), x) == {}  # no relational block: no map
    assert relational_blocks(build_critic("rm-l-l", 4)) == {}


def test_a_map_is_the_attention_of_the_forward_pass_it_was_captured_from() -> None:
    torch.manual_seed(1)
    actor = build_actor("rm-nl-nl", 4, 3).eval()
    block = relational_blocks(actor)["block0"]
    seen = {}
    block.register_forward_hook(lambda m, args, out: seen.setdefault("u", args[0].detach()))
    x = pixels(3)
    maps = attention_maps(actor, x, index=2)
    torch.testing.assert_close(torch.from_numpy(maps["block0"][0]), block.attention(seen["u"])[2])


def test_hooks_exist_only_inside_the_capture() -> None:
    block = RelationalBlock(4)
    with capture_inputs({"block0": block}) as got:
        assert len(block._forward_pre_hooks) == 1
        block(torch.randn(2, 4, 3, 3))
    assert len(block._forward_pre_hooks) == 0
    assert got["block0"].shape == (2, 4, 3, 3)


def known_block(hot: tuple[int, int]) -> tuple[nn.Module, torch.Tensor]:
    """A block whose every query attends to position ``hot`` of a 4x4 grid (q = 1, k = 10 * channel 0)."""
    block = RelationalBlock(2)  # q, k, v: 1 channel each
    with torch.no_grad():
        block.q.weight.zero_()
        block.q.bias.fill_(1.0)
        block.k.weight.zero_()
        block.k.weight[0, 0] = 10.0
        block.k.bias.zero_()
    u = torch.zeros(1, 2, 4, 4)
    u[0, 0, hot[0], hot[1]] = 1.0  # logits q_i . k_j = 10 at the hot position, 0 elsewhere
    return nn.Sequential(block), u


def test_a_hand_built_block_gives_the_expected_overlay() -> None:
    hot = (2, 1)  # row, col on the 4x4 grid: 21x21 pixel cells of the 84x84 frame
    net, u = known_block(hot)
    maps = attention_maps(net, u)
    attn, grid = maps["block0"]
    assert grid == (4, 4)
    p = np.exp(10.0) / (np.exp(10.0) + 15)
    expected_row = np.full(16, (1 - p) / 15)
    expected_row[hot[0] * 4 + hot[1]] = p
    np.testing.assert_allclose(attn, np.tile(expected_row, (16, 1)), rtol=1e-5)
    np.testing.assert_allclose(received_mass(attn), expected_row, rtol=1e-5)

    stack = np.full((2, 84, 84), 100, np.uint8)  # k = 2 grayscale frames; the latest is drawn
    stack[0] = 7
    query = parse_query("5,70")  # bottom-left cell (row 3, col 0)
    assert query_index(query, grid, attn) == 12
    image = attention_panels(stack, 1, attn, grid, query, scale=2)
    assert image.shape == (168, 336, 3) and image.dtype == np.uint8
    image = image[::2, ::2]  # undo the nearest-neighbour x2
    left, right = image[:, :84], image[:, 84:]

    def blended(colour):
        return np.rint((1 - ALPHA) * 100 + ALPHA * colour).astype(np.uint8)

    for panel in (left, right):
        hot_cell = panel[hot[0] * 21 + 2 : hot[0] * 21 + 19, hot[1] * 21 + 2 : hot[1] * 21 + 19]
        assert (hot_cell == blended(JET_HIGH)).all(), "the attended cell is the top of the colour map"
        cold = np.ones((84, 84), bool)
        cold[hot[0] * 21 : hot[0] * 21 + 21, hot[1] * 21 : hot[1] * 21 + 21] = False
        cold[63:84, 0:21] = False  # the query's cell (outlined on the left panel)
        assert (panel[cold] == blended(JET_LOW)).all(), "every other cell is the bottom of the colour map"
    x0, y0, x1, y1 = cell_box(12, grid, (84, 84))
    assert (x0, y0, x1, y1) == (0, 63, 21, 84)
    assert (left[y0, x0:x1] == MARKER_RGB).all() and (left[y0:y1, x1 - 1] == MARKER_RGB).all()
    assert (right[y0 + 1, x0 + 1] == blended(JET_LOW)).all()  # no outline on the received map
    # centre and max pick the expected positions
    assert query_index(parse_query("centre"), grid, attn) == 2 * 4 + 2
    assert query_index(parse_query("max"), grid, attn) == hot[0] * 4 + hot[1]


def test_rgb_frames_are_drawn_in_colour() -> None:
    net, u = known_block((0, 0))
    attn, grid = attention_maps(net, u)["block0"]
    stack = np.zeros((3, 84, 84), np.uint8)
    stack[0] = 200  # red
    image = attention_panels(stack, 3, attn, grid, Query("centre"))
    cold = image[60, 60]  # a cold cell: blend of red and JET's lowest colour
    np.testing.assert_array_equal(cold, np.rint((1 - ALPHA) * np.array([200, 0, 0]) + ALPHA * JET_LOW))


@pytest.mark.parametrize(
    "text, fragment",
    [("middle", "expected centre, max"), ("3", "expected centre, max"), ("10,90", "must lie in the 84x84")],
)
def test_bad_query_is_a_clear_error(text: str, fragment: str) -> None:
    with pytest.raises(ConfigError, match="invalid attention_query") as e:
        parse_query(text)
    assert fragment in str(e.value)


def test_policy_config_rejects_a_bad_query() -> None:
    from rm_policy.node import PolicyNodeConfig

    with pytest.raises(ConfigError, match="attention_query 'nowhere'"):
        PolicyNodeConfig(attention_query="nowhere")
    assert PolicyNodeConfig(attention_query="max", attention_hz=2.0).attention_hz == 2.0
