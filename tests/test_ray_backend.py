"""The Ray backend on real Ray clusters started by the tests: same API, same checkpoints.

One local Ray instance (``ray.init(num_cpus=2)``, started by the backend itself), and two Ray
nodes on this machine (``ray start --head``, then ``ray start --address`` for a second node)
to show the workers placed on both. Bounded in time; the clusters are stopped afterwards.
"""

from __future__ import annotations

import functools
import re
import shutil
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest
import torch
from a3c_helpers import cartpole, dying_once_cartpole, raising_cartpole

from microtraffic.a3c import A3C, A3CConfig, WorkerError, load_checkpoint
from microtraffic.cli import main
from microtraffic.nets import mlp_actor_critic

ray = pytest.importorskip("ray")


def _config(**kw):
    base = dict(num_workers=2, n_steps=5, total_frames=3_000, log_interval=0.5, seed=3,
                backend="ray")
    base.update(kw)
    return A3CConfig(**base)


def _steps(trainer: A3C) -> set[int]:
    opt = trainer.optimizers[""]
    return {int(opt.state[p]["step"]) for p in trainer.global_nets[""].parameters()}


@pytest.fixture(scope="module")
def ray_run(tmp_path_factory):
    """One short Ray run, shared by the tests that read it: its trainer, the global weights
    before it, its result and its output folder."""
    out = tmp_path_factory.mktemp("ray")
    trainer = A3C(cartpole, mlp_actor_critic, _config(), output_dir=out, progress=False)
    before = [p.detach().clone() for p in trainer.global_nets[""].parameters()]
    return trainer, before, trainer.train(), out


def test_ray_workers_update_the_parameter_server_asynchronously(ray_run):
    trainer, before, result, _ = ray_run
    assert result.frames >= 3_000
    assert all(n > 0 for n in result.worker_updates.values()), result.worker_updates
    assert sum(result.worker_updates.values()) == result.updates
    assert _steps(trainer) == {result.updates}  # the server's optimiser, copied back
    (a0, b0), (a1, b1) = result.worker_spans[0], result.worker_spans[1]
    assert a0 < b1 and a1 < b0  # the two workers pushed over the same period
    assert all(not torch.equal(b, a) for b, a in zip(before, trainer.global_nets[""].parameters()))
    assert not ray.is_initialized()  # the backend shut down the instance it started


def test_one_checkpoint_format_across_backends(ray_run, tmp_path):
    _, _, r1, ray_out = ray_run
    local = A3C(cartpole, mlp_actor_critic, _config(backend="local", total_frames=6_000),
                output_dir=tmp_path / "local", progress=False)
    local.load(ray_out / "checkpoint.pt")  # a Ray checkpoint resumes locally ...
    assert _steps(local) == {r1.updates}
    r2 = local.train()
    assert r2.updates > r1.updates and _steps(local) == {r2.updates}
    back = A3C(cartpole, mlp_actor_critic, _config(total_frames=9_000),
               output_dir=tmp_path / "back", progress=False)
    back.load(tmp_path / "local" / "checkpoint.pt")  # ... and a local one on Ray
    r3 = back.train()
    assert r3.updates > r2.updates and _steps(back) == {r3.updates}
    assert load_checkpoint(tmp_path / "back" / "checkpoint.pt")["counters"]["updates"] == r3.updates


def test_a_dead_worker_is_restarted_by_ray_and_the_run_goes_on(tmp_path, capfd):
    factory = functools.partial(dying_once_cartpole, str(tmp_path / "killed-once"))
    result = A3C(factory, mlp_actor_critic, _config(total_frames=4_000), progress=False).train()
    assert (tmp_path / "killed-once").exists()  # a worker process did die
    assert result.frames >= 4_000
    assert re.search(r"worker \d was restarted by Ray", capfd.readouterr().err)


def test_a_raising_worker_is_an_error_with_its_traceback(tmp_path):
    trainer = A3C(raising_cartpole, mlp_actor_critic, _config(total_frames=10**9),
                  output_dir=tmp_path, progress=False)
    with pytest.raises(WorkerError, match=r"(?s)worker \d raised:.*simulated failure"):
        trainer.train()
    load_checkpoint(tmp_path / "checkpoint.pt")  # the server's nets were saved


def test_the_parameter_server_dying_ends_the_run_and_keeps_the_last_checkpoint(tmp_path):
    trainer = A3C(cartpole, mlp_actor_critic,
                  _config(total_frames=10**9, checkpoint_interval=0.5), output_dir=tmp_path,
                  progress=False)
    errors: list[BaseException] = []
    thread = threading.Thread(target=lambda: _catch(trainer.train, errors))
    thread.start()
    deadline = time.monotonic() + 90
    saved = None
    while time.monotonic() < deadline:  # a periodic checkpoint of a run that has trained
        if (tmp_path / "checkpoint.pt").exists():
            saved = load_checkpoint(tmp_path / "checkpoint.pt")
            if saved["counters"]["updates"] > 0:
                break
        time.sleep(0.2)
    assert saved is not None and saved["counters"]["updates"] > 0
    ray.kill(trainer._backend.server)
    thread.join(timeout=120)
    assert not thread.is_alive()
    assert errors and "the parameter server is gone" in str(errors[0])
    after = load_checkpoint(tmp_path / "checkpoint.pt")  # intact, and no newer than the kill
    assert after["counters"]["frames"] >= saved["counters"]["frames"]


def _catch(fn, errors):
    try:
        fn()
    except BaseException as err:  # noqa: BLE001 -- handed to the test
        errors.append(err)


@pytest.fixture
def two_node_cluster(tmp_path):
    """A head node and a second node, both on this machine, one CPU each."""
    ray_cli = shutil.which("ray") or str(Path(sys.executable).parent / "ray")
    port = 6390
    env_start = [ray_cli, "start", "--num-cpus=1", "--disable-usage-stats"]
    subprocess.run([*env_start, "--head", f"--port={port}", "--include-dashboard=false"],
                   check=True, capture_output=True, timeout=120)
    try:
        subprocess.run([*env_start, f"--address=127.0.0.1:{port}"], check=True,
                       capture_output=True, timeout=120)
        yield f"127.0.0.1:{port}"
    finally:
        subprocess.run([ray_cli, "stop", "--force"], capture_output=True, timeout=120)


def test_workers_are_placed_on_both_nodes_of_a_cluster(two_node_cluster, capfd):
    result = A3C(cartpole, mlp_actor_critic, _config(ray_address=two_node_cluster),
                 progress=False).train()
    assert all(n > 0 for n in result.worker_updates.values())
    nodes = set(re.findall(r"worker \d started on node (\w+)", capfd.readouterr().err))
    assert len(nodes) == 2, nodes  # one worker on each node


def test_the_cli_trains_the_main_job_on_ray_and_sigterm_stops_it(tmp_path):
    out = tmp_path / "run"
    cmd = [sys.executable, "-m", "microtraffic.cli", "train", "--recipe", "roundabout",
           "--env", "num_envs=2", "--backend", "ray", "--seconds", "120", "--out", str(out),
           "--no-progress", "--checkpoint-interval", "1"]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    deadline = time.monotonic() + 120
    while not (out / "checkpoint.pt").exists() and time.monotonic() < deadline:
        time.sleep(0.5)
    time.sleep(1)
    proc.send_signal(signal.SIGTERM)
    stdout, stderr = proc.communicate(timeout=120)
    assert proc.returncode == 128 + signal.SIGTERM, (stdout, stderr)
    data = load_checkpoint(out / "checkpoint.pt")
    assert data["config"]["backend"] == "ray" and data["counters"]["updates"] > 0


def test_bad_ray_options_are_refused():
    with pytest.raises(ValueError, match="ray_address='x:1' needs backend='ray'"):
        A3CConfig(total_frames=1, ray_address="x:1").validate()
    with pytest.raises(SystemExit):
        main(["train", "gym", "--backend", "spark"])


def test_weights_and_gradients_travel_as_flat_buffers_and_come_back_exact():
    from microtraffic.a3c.ray_backend import FlatTensors, _leaves, pack_grads, unpack_grads

    def net():
        return torch.nn.Sequential(torch.nn.Linear(3, 4), torch.nn.BatchNorm1d(4),
                                   torch.nn.Linear(4, 2))

    torch.manual_seed(0)
    source, target = net(), net()
    source(torch.randn(5, 3))  # moves the batch-norm statistics and its long step counter
    packed = FlatTensors(_leaves(source)).pack()
    assert len(packed) == 2  # one buffer per dtype (float32, int64)
    FlatTensors(_leaves(target)).unpack_into(packed)
    for name, value in source.state_dict().items():
        assert torch.equal(target.state_dict()[name], value), name

    params = list(source.parameters())
    source[2](torch.randn(5, 4)).sum().backward()  # the first layers get no gradient
    flat, present = pack_grads(params)
    assert present == (False, False, False, False, True, True)
    grads = unpack_grads((flat, present), params)
    assert [g is None for g in grads] == [not p for p in present]
    assert all(torch.equal(g, p.grad) for g, p in zip(grads, params) if g is not None)
    with pytest.raises(ValueError, match="gradients for 6 parameters, the net has 4"):
        unpack_grads((flat, present), params[:4])


def test_frames_travel_with_the_push_in_one_round_trip(monkeypatch):
    from types import SimpleNamespace

    from microtraffic.a3c import ray_backend

    calls: list[str] = []
    state = {"frames": 100}

    def push(grads, frames, lr):
        calls.append("push")
        state["frames"] += frames
        return {}, state["frames"], False

    def add_frames(n):
        calls.append("add_frames")
        state["frames"] += n
        return state["frames"], bool(n)

    server = SimpleNamespace(push=SimpleNamespace(remote=push),
                             add_frames=SimpleNamespace(remote=add_frames),
                             weights=SimpleNamespace(remote=dict))
    monkeypatch.setattr(ray_backend, "_ray", lambda: SimpleNamespace(get=lambda ref: ref))
    link = ray_backend.ParameterServerLink(server, queue=None)
    link.attach({})  # asks for the weights and the (resumed) frame total once
    calls.clear()
    assert link.count_frames(40) == 140  # counted here until the push carries it
    link.push([], 1e-3)
    assert calls == ["push"] and state["frames"] == 140
    # a segment, however long, that ends in a push costs no second call ...
    monkeypatch.setattr(ray_backend, "FRAME_SYNC", 0.0)
    assert link.count_frames(10) == 150
    assert calls == ["push"]
    # ... but a worker that does not push (Delayed A3C) still reports, every FRAME_SYNC s
    assert link.count_frames(10) == 160
    assert calls == ["push", "add_frames"] and state["frames"] == 160 and link.stopping()
