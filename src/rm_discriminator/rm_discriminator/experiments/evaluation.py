"""The evaluation core behind ``python -m rm_discriminator.experiments.evaluate`` (torch, OpenCV and MuJoCo at import).

:func:`evaluate_policy` is the reusable core (the report and the benchmarks call it with any
``actor_fn(stacks (B, C*k, H, W) uint8) -> actions (B, A)``); :func:`run` evaluates an
:class:`~rm_discriminator.experiments.evaluate.EvaluateConfig`. The command's config, argument parsing and
``main`` live in ``rm_discriminator.experiments.evaluate``, which imports this module only once a command line has
been parsed (``--help`` and bad flags never import torch).
"""

from __future__ import annotations

import json
import os
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import torch

from rm_discriminator.core.config import LearnerConfig
from rm_discriminator.core.reward_net import build_discriminator
from rm_discriminator.experiments.evaluate import ActorFn, EvaluateConfig, EvaluationError
from rm_discriminator.experts.offset import BASE_ENV, abs_offsets, cart_x, check_target_x
from rm_msgs_py import run_folder
from rm_msgs_py.config import check_choice, check_range, from_dict
from rm_msgs_py.run_folder import load_checkpoint
from rm_msgs_py.runtime import resolve_device, set_random_seed
from rm_policy.attention import capture_inputs, maps_from_inputs, relational_blocks
from rm_policy.framestack import FrameStack
from rm_policy.overlay import attention_panels, latest_frame_rgb, parse_query, side_by_side
from rm_policy.trained import PolicyLoadError, resolve_checkpoint
from rm_policy.trained import load_policy as load_trained
from rm_policy.variants import build_critic
from rm_sim.pixel_env import Occlusion, PixelEnv
from rm_sim.specs import get_spec


# ------------------------------------------------------------------------------------------------ core
def make_occlusion(period: int, size: int, duration: int = 0, value: int = 0):
    """``rm_sim.pixel_env.Occlusion`` for the robustness study, or None when ``period == 0``.

    ``duration`` 0 = half the period (rounded up): the patch is there half of the time.
    """
    if period == 0:
        return None
    return Occlusion(period=period, duration=duration or max(1, (period + 1) // 2), size=size, value=value)


def evaluate_policy(
    actor_fn: ActorFn,
    env_id: str,
    episodes: int,
    seed: int,
    k: int,
    colors: int = 1,
    *,
    size: int = 84,
    occlusion=None,
    max_steps: int = 0,
    record_episodes: int = 0,
    target_x: float | None = None,
) -> dict[str, Any]:
    """Run ``episodes`` episodes of ``actor_fn`` from pixels, all environments in lockstep (one batch per step).

    Episode ``i`` runs in its own ``PixelEnv`` reset with seed ``seed + i``; ``occlusion`` (an
    ``rm_sim.pixel_env.Occlusion``) is painted on every frame the agent sees. ``max_steps`` > 0 cuts episodes short
    (their return so far is reported; 0 = the environment's time limit). The first ``record_episodes``
    episodes' frames are kept in ``result["frames"]`` (a list of ``(T+1, C, H, W)`` uint8 arrays).
    ``target_x`` (InvertedPendulum-v5 only: the offset probe, ``rm_discriminator.experts.offset``) adds the probe
    metric: ``abs_offsets`` (per episode, the mean |x - x*| of the cart after each step) and their mean
    ``mean_abs_offset``.

    Returns ``{env, episodes, seed, k, colors, occlusion, returns, lengths, mean_return, std_return,
    min_return, max_return, mean_length, std_length, min_length, max_length}`` (+ ``frames``).
    """
    check_range("episodes", episodes, 1)
    check_range("seed", seed, 0)
    check_range("k", k, 1)
    check_range("max_steps", max_steps, 0)
    if target_x is not None:
        check_target_x(target_x)
        if env_id != BASE_ENV:
            raise EvaluationError(
                f"target_x {target_x} is the offset probe's metric of {BASE_ENV}, not of {env_id}; drop --target-x"
            )
    xs: list[list[float]] = [[] for _ in range(episodes)]
    envs: list[PixelEnv] = []
    try:
        for i in range(episodes):
            first = envs[0] if envs else None
            envs.append(
                PixelEnv(
                    env_id,
                    seed=seed + i,
                    colors=colors,
                    size=size,
                    occlusion=occlusion,
                    share_renderer_with=first,
                )
            )
        spec = envs[0].spec
        stacks = FrameStack(episodes, k, envs[0].frame_shape)
        frames: list[list[np.ndarray]] = [[] for _ in range(min(record_episodes, episodes))]
        for i, env in enumerate(envs):
            frame, _ = env.reset(seed=seed + i)
            stacks.reset(i, frame)
            if i < len(frames):
                frames[i].append(frame)
        returns = np.zeros(episodes)
        lengths = np.zeros(episodes, dtype=np.int64)
        alive = np.ones(episodes, dtype=bool)
        while alive.any():
            idx = np.flatnonzero(alive)
            actions = np.asarray(actor_fn(stacks.stacks(idx)), dtype=np.float64)  # (B, A)
            if actions.shape != (idx.size, spec.action_dim):
                raise EvaluationError(
                    f"actor_fn returned actions of shape {actions.shape} for {idx.size} states: expected "
                    f"({idx.size}, {spec.action_dim}), one {env_id} action per stacked state"
                )
            for j, i in enumerate(idx):
                frame, reward, terminated, truncated, _ = envs[i].step(actions[j])
                returns[i] += reward
                lengths[i] += 1
                if target_x is not None:
                    xs[i].append(cart_x(envs[i]))
                if i < len(frames):
                    frames[i].append(frame)
                if terminated or truncated or (max_steps and lengths[i] >= max_steps):
                    alive[i] = False
                else:
                    stacks.push(i, frame)
    finally:
        for env in reversed(envs):  # the first one owns the shared renderer: close it last
            env.close()
    result: dict[str, Any] = {
        "env": env_id,
        "episodes": int(episodes),
        "seed": int(seed),
        "k": int(k),
        "colors": int(colors),
        "occlusion": None
        if occlusion is None
        else {
            "period": occlusion.period,
            "duration": occlusion.duration,
            "size": occlusion.size,
            "value": occlusion.value,
        },
        "returns": [float(r) for r in returns],
        "lengths": [int(n) for n in lengths],
        **return_stats(returns, lengths),
    }
    if target_x is not None:
        offsets = [abs_offsets(x, target_x) for x in xs]
        result.update(target_x=float(target_x), abs_offsets=offsets, mean_abs_offset=float(np.mean(offsets)))
    if frames:
        result["frames"] = [np.stack(f) for f in frames]
    return result


def return_stats(
    returns: Sequence[float] | np.ndarray, lengths: Sequence[int] | np.ndarray
) -> dict[str, float]:
    """mean/std/min/max of the returns and the episode lengths (std: population, ddof=0)."""
    r = np.asarray(returns, dtype=np.float64)
    n = np.asarray(lengths, dtype=np.float64)
    return {
        "mean_return": float(r.mean()),
        "std_return": float(r.std()),
        "min_return": float(r.min()),
        "max_return": float(r.max()),
        "mean_length": float(n.mean()),
        "std_length": float(n.std()),
        "min_length": float(n.min()),
        "max_length": float(n.max()),
    }


def write_video(path: str | Path, episodes: Sequence[np.ndarray], fps: float, scale: int = 4) -> Path:
    """Write episodes one after the other as an mp4 (mp4v): ``(T, C, H, W)`` uint8 agent frames upscaled ``scale``x
    (nearest neighbour), or ``(T, H, W, 3)`` uint8 RGB images (``attention_video``'s) as they are."""
    path = Path(path)
    if not episodes:
        raise EvaluationError("no frames to write: expected at least one recorded episode")
    path.parent.mkdir(parents=True, exist_ok=True)
    rgb = episodes[0].ndim == 4 and episodes[0].shape[-1] == 3 and episodes[0].shape[1] > 3
    if rgb:
        _, h, w, _ = episodes[0].shape
        size = (w, h)
    else:
        _, c, h, w = episodes[0].shape
        size = (w * scale, h * scale)
    tmp = path.with_name(f".{path.stem}.tmp{path.suffix or '.mp4'}")
    writer = cv2.VideoWriter(str(tmp), cv2.VideoWriter_fourcc(*"mp4v"), float(fps), size)
    if not writer.isOpened():
        raise EvaluationError(
            f"OpenCV cannot open a video writer for {path} (mp4v): expected an OpenCV build with FFMPEG; "
            "use a path ending in .mp4"
        )
    try:
        for ep in episodes:
            for frame in ep:
                if rgb:
                    writer.write(cv2.cvtColor(np.ascontiguousarray(frame), cv2.COLOR_RGB2BGR))
                    continue
                img = frame[0] if c == 1 else frame.transpose(1, 2, 0)
                img = cv2.resize(img, size, interpolation=cv2.INTER_NEAREST)
                writer.write(cv2.cvtColor(img, cv2.COLOR_GRAY2BGR if c == 1 else cv2.COLOR_RGB2BGR))
            # one black frame between episodes
            writer.write(np.zeros((size[1], size[0], 3), np.uint8))
    finally:
        writer.release()
    os.replace(tmp, path)
    return path


def attention_video(
    episodes: Sequence[np.ndarray], k: int, colors: int, nets: dict[str, Any], query: str = "centre", scale: int = 4,
    batch: int = 32,
) -> list[np.ndarray]:  # fmt: skip
    """``frame | policy attention | reward attention`` side by side for every recorded step.

    ``episodes``: ``(T, C, H, W)`` uint8 frames as the agent saw them; the stacked states are rebuilt exactly as
    during the evaluation (``FrameStack``, padded with the first frame). ``nets``: ``{"policy": actor, "reward":
    discriminator}`` (a network without relational blocks, or None, is left out); each shows its first block as
    ``[query map | received map]`` (``rm_policy.overlay``). Returns one ``(T, H*scale, W', 3)`` uint8 array per
    episode.
    """
    q = parse_query(query)
    first_blocks = {}
    for name, net in nets.items():
        blocks = relational_blocks(net) if net is not None else {}
        if blocks:
            first_blocks[name] = (net.eval(), {"block0": blocks["block0"]})
    if not first_blocks:
        raise EvaluationError(
            "--attention: neither the policy nor the reward network of this checkpoint has a relational block "
            "(variant baseline / a local policy without a reward network): expected a rm-* variant"
        )
    out = []
    for frames in episodes:
        stacks = FrameStack(1, k, frames.shape[1:])
        states = np.stack([stacks.observe(0, f, t).copy() for t, f in enumerate(frames)])  # (T, C*k, H, W)
        images = []
        for i in range(0, len(states), batch):
            chunk = states[i : i + batch]
            captured = {}
            for name, (net, blocks) in first_blocks.items():
                device = next(net.parameters()).device
                with torch.no_grad(), capture_inputs(blocks) as inputs:
                    net(torch.from_numpy(chunk).to(device))
                captured[name] = (blocks, inputs)
            for j, state in enumerate(chunk):
                frame = latest_frame_rgb(state, colors)
                big = cv2.resize(
                    frame, (frame.shape[1] * scale, frame.shape[0] * scale), interpolation=cv2.INTER_NEAREST
                )
                panels = [big]
                for blocks, inputs in captured.values():
                    attn, grid = maps_from_inputs(blocks, inputs, j)["block0"]
                    panels.append(attention_panels(state, colors, attn, grid, q, scale))
                images.append(side_by_side(panels))
        out.append(np.stack(images))
    return out


# ------------------------------------------------------------------------------------------------ checkpoints
def load_policy(path: str | Path, device: str = "cpu", env_id: str = ""):
    """``rm_policy.trained.load_policy``, its errors as :class:`EvaluationError`."""
    try:
        return load_trained(path, device=device, env_id=env_id)
    except PolicyLoadError as exc:
        raise EvaluationError(str(exc)) from None


def load_network(path: str | Path, net: str, device: str = "cpu"):
    """The ``value`` (critic) or ``reward`` (discriminator) network of a learner checkpoint, eval mode; None when
    the checkpoint has none (no reward network for plain RL or reward_mode constant)."""
    check_choice("net", net, ("value", "reward"))
    try:
        ckpt, _run = resolve_checkpoint(path)
    except PolicyLoadError as exc:
        raise EvaluationError(str(exc)) from None
    tensors, meta = load_checkpoint(ckpt, device="cpu")
    cfg = from_dict(LearnerConfig, {**meta["learner_config"], "device": "cpu"}, source=str(ckpt))
    prefix = "critic." if net == "value" else "disc."
    sd = {k[len(prefix) :]: v for k, v in tensors.items() if k.startswith(prefix)}
    if not sd:
        return None
    if net == "value":
        module = build_critic(cfg.policy_arch, cfg.in_channels)
    else:
        module = build_discriminator(cfg.variant, cfg.in_channels, spectral_norm=cfg.disc_spectral_norm)
    try:
        module.load_state_dict(sd, strict=True)
    except RuntimeError as exc:
        raise EvaluationError(
            f"checkpoint {ckpt}: the {net} network weights do not fit a {cfg.variant} {net} network "
            f"({str(exc).splitlines()[0]}); expected a checkpoint of rm_discriminator.core.checkpoint"
        ) from None
    return module.to(torch.device(device)).eval()


def actor_fn_of(actor, device, sample: bool, seed: int) -> ActorFn:
    """``actor_fn`` for :func:`evaluate_policy`: mean action, or a sample drawn with its own seeded generator."""
    dev = torch.device(device)
    gen = torch.Generator(device=dev)
    gen.manual_seed(int(seed))

    @torch.no_grad()
    def act(stacks: np.ndarray) -> np.ndarray:
        obs = torch.from_numpy(np.ascontiguousarray(stacks)).to(dev)  # (B, C*k, H, W) uint8
        action, _ = actor.act(obs, deterministic=not sample, generator=gen)
        return action.double().cpu().numpy()

    return act


def run(cfg: EvaluateConfig) -> dict[str, Any]:
    """Evaluate as configured; returns the result (without frames)."""
    set_random_seed(cfg.seed)
    if cfg.torch_threads:
        torch.set_num_threads(cfg.torch_threads)
    device = resolve_device(cfg.device)
    policy = load_policy(cfg.checkpoint, device=str(device), env_id=cfg.env)  # EvaluationError if unusable
    spec = get_spec(policy.env_id)
    occlusion = make_occlusion(
        cfg.occlusion_period, cfg.occlusion_size, cfg.occlusion_duration, cfg.occlusion_value
    )
    result = evaluate_policy(
        actor_fn_of(policy.actor, device, cfg.sample, cfg.seed),
        policy.env_id,
        cfg.episodes,
        cfg.seed,
        policy.k,
        policy.colors,
        occlusion=occlusion,
        max_steps=cfg.max_steps,
        record_episodes=cfg.video_episodes if cfg.video else 0,
        target_x=cfg.target_x,
    )
    frames = result.pop("frames", None)
    if cfg.video:
        if cfg.attention:
            nets = {"policy": policy.actor, "reward": load_network(policy.checkpoint, "reward", str(device))}
            frames = attention_video(
                frames, policy.k, policy.colors, nets, cfg.attention_query, cfg.video_scale
            )
        write_video(cfg.video, frames, fps=1.0 / spec.dt, scale=cfg.video_scale)
        result["video"] = cfg.video
    result.update(
        checkpoint=str(policy.checkpoint),
        variant=policy.variant,
        global_step=policy.global_step,
        sample=cfg.sample,
        condition=cfg.condition,
    )
    if cfg.record:
        if cfg.record == "auto":
            if policy.run_dir is None:
                raise EvaluationError(
                    f"--record auto: {policy.checkpoint} is not inside a run folder (<run>/checkpoints/); "
                    "pass --record FILE.json"
                )
            out = policy.run_dir / run_folder.EVALUATIONS / f"{policy.checkpoint.stem}_{cfg.condition}.json"
        else:
            out = Path(cfg.record)
        out.parent.mkdir(parents=True, exist_ok=True)
        tmp = out.with_name(f".{out.name}.tmp")
        tmp.write_text(json.dumps(result, indent=1) + "\n")
        os.replace(tmp, out)
        result["record"] = str(out)
    return result
