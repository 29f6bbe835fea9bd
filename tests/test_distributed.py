"""rm_discriminator.core.distributed: 2 real learner processes (gloo, env:// rendezvous) with different seeds and
different data keep identical parameters through Algorithm-1 updates; one learner needs no process group."""

from __future__ import annotations

import os
import socket
import subprocess
import sys
import textwrap

import numpy as np
import pytest
import torch
from test_learner import ACTION_DIM, flat_params, random_rollout, random_sampler, tiny_config, tiny_ppo

from rm_discriminator.core import distributed
from rm_discriminator.core.learner import Learner
from rm_msgs_py.errors import ConfigError

WORKER = textwrap.dedent(
    """
    import sys
    import numpy as np
    import torch
    sys.path.insert(0, sys.argv[4])
    from test_learner import ACTION_DIM, flat_params, random_rollout, random_sampler, tiny_config, tiny_ppo
    from rm_discriminator.core import distributed
    from rm_discriminator.core.learner import Learner

    rank, port, out = int(sys.argv[1]), int(sys.argv[2]), sys.argv[3]
    torch.set_num_threads(1)
    group = distributed.init_learners(rank, 2, master_addr="127.0.0.1", master_port=port, timeout_s=120)
    assert distributed.is_distributed() and group.world_size == 2 and group.backend == "gloo"
    # learners differ only by their seed: their networks start different (before the broadcast) and their data differ
    learner = Learner(tiny_config(seed=10 + rank), ACTION_DIM, tiny_ppo(), group=group)
    init = flat_params(learner)
    metrics = {}
    for it in range(2):
        metrics = learner.update(random_rollout(100 * rank + it), random_sampler(7 + rank))
    mean = distributed.mean_metrics({"losses/disc_bce": metrics["losses/disc_bce"]})
    # closed form: loss_r = sum(W x_r + b) with x_r = (r + 1, r + 1, r + 1) -> dW_r = x_r, db_r = 1
    lin = torch.nn.Linear(3, 1)
    lin(torch.full((1, 3), float(rank + 1))).sum().backward()
    distributed.average_gradients([lin])
    np.savez(out, init=init.numpy(), final=flat_params(learner).numpy(),
             bce=metrics["losses/disc_bce"], bce_mean=mean["losses/disc_bce"],
             lin_w=lin.weight.grad.numpy(), lin_b=lin.bias.grad.numpy())
    distributed.shutdown_learners()
    """
)


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_two_learner_processes_keep_identical_parameters_while_their_data_differ(tmp_path):
    port = _free_port()
    tests_dir = os.path.dirname(__file__)
    env = {
        k: v for k, v in os.environ.items() if k not in ("MASTER_ADDR", "MASTER_PORT", "RANK", "WORLD_SIZE")
    }
    procs = [
        subprocess.Popen(
            [
                sys.executable,
                "-c",
                WORKER,
                str(rank),
                str(port),
                str(tmp_path / f"rank{rank}.npz"),
                tests_dir,
            ],
            env=env,
            stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT,
            text=True,
        )
        for rank in range(2)
    ]
    try:
        outputs = [p.communicate(timeout=400)[0] for p in procs]
    finally:
        for p in procs:
            if p.poll() is None:
                p.kill()
    for rank, (p, out) in enumerate(zip(procs, outputs)):
        assert p.returncode == 0, f"learner {rank} failed:\n{out}"
    r0, r1 = (np.load(tmp_path / f"rank{r}.npz", allow_pickle=False) for r in range(2))
    np.testing.assert_array_equal(r0["init"], r1["init"])  # rank 0's initial parameters were broadcast
    np.testing.assert_array_equal(r0["final"], r1["final"])  # averaged gradients: still identical
    assert not np.array_equal(r0["init"], r0["final"])  # and they did learn
    assert float(r0["bce"]) != float(r1["bce"])  # on different data
    assert float(r0["bce_mean"]) == pytest.approx(0.5 * (float(r0["bce"]) + float(r1["bce"])))
    for r in (r0, r1):  # the mean of the learners' gradients (1 and 2), not their sum (Adam hides a scale)
        assert r["lin_w"].tolist() == [[1.5, 1.5, 1.5]] and r["lin_b"].tolist() == [1.0]

    # rank 0 alone on its own data (no averaging) ends elsewhere: the other learner's gradients counted
    alone = Learner(tiny_config(seed=10), ACTION_DIM, tiny_ppo())
    # same start (up to the last bits: the orthogonal init's QR depends on the thread count)
    np.testing.assert_allclose(flat_params(alone).numpy(), r0["init"], atol=1e-6)
    for it in range(2):
        alone.update(random_rollout(it), random_sampler(7))
    assert not np.allclose(flat_params(alone).numpy(), r0["final"])


def test_single_learner_has_no_process_group_and_no_op_averaging():
    group = distributed.init_learners(0, 1)
    assert group.world_size == 1 and group.backend is None and group.is_main
    assert not distributed.is_distributed() and distributed.world_size() == 1
    m = torch.nn.Linear(2, 1)
    m(torch.ones(1, 2)).sum().backward()
    before = m.weight.grad.clone()
    distributed.average_gradients([m])
    assert torch.equal(m.weight.grad, before)
    assert distributed.mean_metrics({"a": 1.0}) == {"a": 1.0}


def test_bad_group_arguments_give_clear_errors(monkeypatch):
    with pytest.raises(ConfigError, match=r"invalid learners 0: expected a number of learners >= 1"):
        distributed.init_learners(0, 0)
    with pytest.raises(ConfigError, match=r"invalid learner rank 2: expected 0 <= rank < 2"):
        distributed.init_learners(2, 2)
    with pytest.raises(ConfigError, match=r"invalid backend 'mpi': expected one of auto, gloo, nccl"):
        distributed.init_learners(0, 2, backend="mpi")
    monkeypatch.delenv("MASTER_PORT", raising=False)
    with pytest.raises(ConfigError, match=r"no rendezvous port; set MASTER_PORT"):
        distributed.init_learners(0, 2)
