"""Evaluate a trained policy from pixels: ``python -m rm_discriminator.experiments.evaluate CHECKPOINT [options]``.

``CHECKPOINT`` is a learner checkpoint (``runs/<name>/checkpoints/iter_*.safetensors``, format of
``rm_discriminator.core.checkpoint``) or a run folder (its latest checkpoint is used). The policy runs in M fresh
``rm_sim.pixel_env.PixelEnv`` environments, episode ``i`` reset with seed ``seed + i`` (evaluation seeds are their
own: the default 1_000_000 is far from any training seed), on k-stacked frames exactly as during training
(``rm_policy.framestack.FrameStack``: padded with the first frame at an episode start). It takes the mean
action by default (``--sample`` draws from the Gaussian policy instead, with a generator seeded by ``seed``),
and reports mean/std/min/max of the true return and of the episode length::

    python -m rm_discriminator.experiments.evaluate runs/my-run --episodes 10 --json
    python -m rm_discriminator.experiments.evaluate runs/my-run --video gait.mp4 --video-episodes 2
    python -m rm_discriminator.experiments.evaluate runs/my-run --occlusion-period 20 --occlusion-duration 5 \\
        --occlusion-size 30 --record auto       # robustness study -> runs/my-run/evaluations/*.json

``--video`` writes the evaluation episodes as the agent sees them (occlusion included), upscaled with
nearest-neighbour interpolation, at the environment's control rate, through OpenCV's ``VideoWriter`` (mp4v).

This module holds the command's config and ``main`` and imports neither torch nor OpenCV nor MuJoCo: ``--help``
and bad flags stay fast. The evaluation itself (:func:`~rm_discriminator.experiments.evaluation.evaluate_policy`,
the reusable core the report and the benchmarks call with any
``actor_fn(stacks (B, C*k, H, W) uint8) -> actions (B, A)``) is ``rm_discriminator.experiments.evaluation``.
"""

from __future__ import annotations

import json
import sys
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from rm_msgs_py.config import check_choice, check_range, parse_args
from rm_msgs_py.errors import ConfigError
from rm_policy.overlay import parse_query

ActorFn = Callable[[np.ndarray], np.ndarray]
"""``stacks (B, C*k, H, W) uint8 -> actions (B, action_dim)``."""

DEFAULT_EVAL_SEED = 1_000_000
"""First evaluation seed: episode i uses DEFAULT_EVAL_SEED + i, never a training seed (those are small)."""


class EvaluationError(ValueError):
    """A checkpoint or run folder that cannot be evaluated."""


# ------------------------------------------------------------------------------------------------ CLI
@dataclass
class EvaluateConfig:
    """Evaluate a policy checkpoint from pixels in fresh environments; report return and episode length."""

    checkpoint: str = ""
    """Checkpoint file (checkpoints/iter_*.safetensors) or run folder (its latest checkpoint)."""
    episodes: int = 10
    """Evaluation episodes M, each in its own fresh environment."""
    seed: int = DEFAULT_EVAL_SEED
    """Seed of episode 0; episode i is reset with seed + i (and --sample draws with this seed)."""
    sample: bool = False
    """Sample actions from the Gaussian policy instead of taking its mean."""
    json: bool = False
    """Print the result as one JSON object (returns and lengths of every episode included)."""
    env: str = ""
    """Environment id; empty = the one the checkpoint was trained on."""
    device: str = "auto"
    """Torch device: auto (CUDA when present), cpu or cuda."""
    torch_threads: int = 1
    """CPU threads of torch (torch.set_num_threads); 0 = torch's default (all cores: slow on a busy machine)."""
    max_steps: int = 0
    """Cut episodes after this many steps (0 = the environment's time limit)."""
    video: str = ""
    """Write the first --video-episodes evaluation episodes, as the agent sees them, to this mp4 file."""
    video_episodes: int = 1
    """Episodes recorded in the video."""
    video_scale: int = 4
    """Upscaling factor of the video frames (nearest neighbour): 84 px -> 336 px by default."""
    attention: bool = False
    """Draw the video as frame | policy attention | reward attention (first relational block of each network)."""
    attention_query: str = "centre"
    """Query position of --attention: centre, max (the most attended position) or x,y (frame pixels)."""
    occlusion_period: int = 0
    """Robustness study: an occluding patch appears every P steps (0 = no occlusion)."""
    occlusion_duration: int = 0
    """Steps the patch stays each period (0 = half the period)."""
    occlusion_size: int = 24
    """Side of the square occluding patch in pixels (centred in the 84x84 frame)."""
    occlusion_value: int = 0
    """Pixel value of the patch (0 black, 255 white)."""
    target_x: float | None = None
    """Offset probe (InvertedPendulum-v5): also report the mean |x - x*| of the cart for this x* (m)."""
    record: str = ""
    """Also write the result as JSON to this file; 'auto' = <run folder>/evaluations/<checkpoint>_<condition>.json
    (read by rm_discriminator.experiments.report's robustness table)."""

    def __post_init__(self) -> None:
        check_range("episodes", self.episodes, 1, 10_000)
        check_range("seed", self.seed, 0)
        check_choice("device", self.device, ("auto", "cpu", "cuda"))
        check_range("max_steps", self.max_steps, 0)
        check_range("torch_threads", self.torch_threads, 0, 256)
        check_range("video_episodes", self.video_episodes, 1, self.episodes)
        check_range("video_scale", self.video_scale, 1, 16)
        check_range("occlusion_period", self.occlusion_period, 0)
        check_range("occlusion_duration", self.occlusion_duration, 0, max(self.occlusion_period, 0))
        check_range("occlusion_size", self.occlusion_size, 1, 4096)
        check_range("occlusion_value", self.occlusion_value, 0, 255)
        if not self.checkpoint:
            raise ConfigError(
                "invalid checkpoint '': expected a checkpoint file or a run folder, e.g. "
                "python -m rm_discriminator.experiments.evaluate runs/<name>"
            )
        if self.target_x is not None:
            _implementation().check_target_x(
                self.target_x
            )  # the offset probe's range (its home imports torch)
        if self.video and not self.video.endswith(".mp4"):
            raise ConfigError(f"invalid video {self.video!r}: expected a file name ending in .mp4")
        if self.attention and not self.video:
            raise ConfigError(
                "invalid attention True without a video: --attention draws into the evaluation video; pass "
                "--video FILE.mp4 too"
            )
        parse_query(self.attention_query)

    @property
    def condition(self) -> str:
        """Short name of the evaluation condition (file names of --record auto)."""
        name = "clean"
        if self.occlusion_period:
            d = self.occlusion_duration or max(1, (self.occlusion_period + 1) // 2)
            name = f"occ-p{self.occlusion_period}-d{d}-s{self.occlusion_size}"
        return name + ("-sampled" if self.sample else "")


def _implementation():
    """``rm_discriminator.experiments.evaluation`` (torch, OpenCV, MuJoCo): the one place this command imports it."""
    from rm_discriminator.experiments import evaluation

    return evaluation


def format_result(result: dict[str, Any]) -> str:
    """Human-readable summary of an evaluation."""
    occ = result.get("occlusion")
    cond = (
        "" if not occ else f", occlusion period={occ['period']} duration={occ['duration']} size={occ['size']}"
    )
    lines = [
        f"{result['env']} {result.get('variant', '')} k={result['k']} ({result['episodes']} episodes, seeds "
        f"{result['seed']}..{result['seed'] + result['episodes'] - 1}, "
        f"{'sampled' if result.get('sample') else 'mean'} action{cond})",
        f"  return: mean {result['mean_return']:.2f}  std {result['std_return']:.2f}  "
        f"min {result['min_return']:.2f}  max {result['max_return']:.2f}",
        f"  length: mean {result['mean_length']:.1f}  std {result['std_length']:.1f}  "
        f"min {result['min_length']:.0f}  max {result['max_length']:.0f}",
    ]
    if "mean_abs_offset" in result:
        lines.append(f"  mean |x - x*|: {result['mean_abs_offset']:.3f} m (x* = {result['target_x']:+.2f})")
    if "checkpoint" in result:
        lines.append(f"  checkpoint: {result['checkpoint']} (trained {result['global_step']} steps)")
    for key in ("video", "record"):
        if key in result:
            lines.append(f"  {key}: {result[key]}")
    return "\n".join(lines)


def main(argv: Sequence[str] | None = None) -> int:
    """``python -m rm_discriminator.experiments.evaluate CHECKPOINT [--episodes M --seed S --sample --json --video F.mp4 ...]``."""
    argv = list(sys.argv[1:] if argv is None else argv)
    if argv and not argv[0].startswith("-"):
        argv = ["--checkpoint", argv[0], *argv[1:]]
    cfg = parse_args(EvaluateConfig, argv, prog="python -m rm_discriminator.experiments.evaluate")
    try:
        result = _implementation().run(cfg)
    except (EvaluationError, ConfigError, FileNotFoundError) as exc:
        print(f"evaluate: error: {exc}", file=sys.stderr)
        return 2
    except ValueError as exc:  # CheckpointError and friends
        print(f"evaluate: error: {exc}", file=sys.stderr)
        return 2
    print(json.dumps(result) if cfg.json else format_result(result), flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
