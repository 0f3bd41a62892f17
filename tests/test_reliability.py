"""Faults and bad input: no silent success, no poisoned weights, no orphan workers.

Each test injects one fault (an env that raises or dies, rewards that turn NaN or huge, a
signal to the parent, a damaged checkpoint, a full disk) and checks what docs/reliability.md
promises. Bounded in time; worker processes are looked up in /proc (Linux).
"""

from __future__ import annotations

import errno
import math
import multiprocessing
import random
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch
from a3c_helpers import cartpole, poisoned_cartpole, raising_cartpole

import microtraffic.a3c.checkpoint as checkpoint_mod
import microtraffic.a3c.trainer as trainer_mod
from microtraffic.a3c import (
    A3C,
    A3CConfig,
    WorkerError,
    load_checkpoint,
    save_checkpoint,
)
from microtraffic.a3c.checkpoint import FORMAT
from microtraffic.cli import main
from microtraffic.nets import mlp_actor_critic

LINUX = sys.platform.startswith("linux")


def _config(**kw):
    base = dict(num_workers=2, n_steps=5, total_frames=4_000, log_interval=0.2, seed=3)
    base.update(kw)
    return A3CConfig(**base)


def _finite(trainer: A3C) -> bool:
    return all(bool(torch.isfinite(p).all()) for net in trainer.global_nets.values()
               for p in net.parameters())


# -- 1. worker errors always reach the parent ---------------------------------------------
@pytest.mark.parametrize("workers", [1, 2])
def test_a_raising_worker_is_an_error_never_a_success(workers, tmp_path):
    trainer = A3C(raising_cartpole, mlp_actor_critic,
                  _config(num_workers=workers, total_frames=10**9), output_dir=tmp_path,
                  progress=False)
    start = time.monotonic()
    with pytest.raises(WorkerError, match=r"(?s)worker \d raised:.*simulated failure") as err:
        trainer.train()
    assert time.monotonic() - start < 30
    assert not multiprocessing.active_children()
    # the parent saved the (finite) global nets before raising, and says where
    assert "saved to" in str(err.value)
    data = load_checkpoint(tmp_path / "checkpoint.pt")
    assert set(data["nets"]) == {""}


# -- 2. non-finite rewards never reach the shared weights ---------------------------------
@pytest.mark.parametrize("value", [math.nan, math.inf, 1e30])
def test_persistent_non_finite_losses_stop_the_run_with_weights_intact(value, tmp_path):
    factory = _partial(poisoned_cartpole, after=40, value=value)
    trainer = A3C(factory, mlp_actor_critic,
                  _config(total_frames=10**9, max_bad_updates=5), output_dir=tmp_path,
                  progress=False)
    with pytest.raises(WorkerError, match=r"5 updates in a row had a non-finite loss term "
                                          r"[a-z_, ]*loss_critic[a-z_, ]* \(max_bad_updates=5\)"):
        trainer.train()
    assert _finite(trainer)
    for state in trainer.optimizers[""].state.values():
        assert all(bool(torch.isfinite(t).all()) for t in state.values())
    load_checkpoint(tmp_path / "checkpoint.pt")  # finite, or it would be refused


def test_a_transient_non_finite_reward_is_skipped_counted_and_logged(tmp_path):
    factory = _partial(poisoned_cartpole, after=40, value=math.nan, lasting=2)
    trainer = A3C(factory, mlp_actor_critic, _config(total_frames=3_000),
                  output_dir=tmp_path, progress=False)
    result = trainer.train()
    assert 1 <= result.bad_updates[""] <= 4  # one or two segments per worker held the NaN
    assert _finite(trainer)
    opt = trainer.optimizers[""]
    steps = {int(opt.state[p]["step"]) for p in trainer.global_nets[""].parameters()}
    assert steps == {result.updates}  # the skipped updates were not applied
    (log,) = tmp_path.rglob("bad_updates.csv")  # TorchRL's CSV logger: "step,value" lines
    assert float(log.read_text().splitlines()[-1].split(",")[1]) == result.bad_updates[""]


def test_evaluate_refuses_a_checkpoint_with_non_finite_weights(tmp_path, capsys):
    trainer = A3C(cartpole, mlp_actor_critic, _config(total_frames=400), output_dir=tmp_path,
                  progress=False, meta={"env": {"name": "gym", "kwargs": {"id": "CartPole-v1"},
                                                "transforms": []},
                                        "nets": {"factory": "mlp"}})
    trainer.train()
    data = torch.load(tmp_path / "checkpoint.pt", weights_only=True)
    name = next(iter(data["nets"][""]))
    data["nets"][""][name].fill_(math.nan)
    torch.save(data, tmp_path / "nan.pt")  # written around save_checkpoint, which refuses
    with pytest.raises(ValueError, match="non-finite weights"):
        save_checkpoint(tmp_path / "refused.pt", {k: v for k, v in data.items()
                                                  if k != "format"})
    assert not (tmp_path / "refused.pt").exists()
    assert main(["evaluate", str(tmp_path / "nan.pt"), "--episodes", "2"]) == 2
    err = capsys.readouterr().err
    assert "non-finite weights" in err and name in err


# -- 3. signals: stop, checkpoint, exit 128 + signal; no orphans ----------------------------
def _workers_of(pid: int) -> list[int]:
    """Live spawned worker processes whose parent is ``pid``."""
    found = []
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit():
            continue
        try:
            stat = (entry / "stat").read_text()
            cmd = (entry / "cmdline").read_bytes()
        except OSError:
            continue
        state, ppid = stat.rsplit(")", 1)[1].split()[:2]
        if int(ppid) == pid and state != "Z" and b"spawn_main" in cmd:
            found.append(int(entry.name))
    return found


def _alive(pid: int) -> bool:
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except OSError:
        return False
    return state != "Z"


def _start_training(out: Path, pushing: bool = True) -> tuple[subprocess.Popen, list[int]]:
    cmd = [sys.executable, "-m", "microtraffic.cli", "train", "gym", "id=CartPole-v1",
           "num_envs=4", "--workers", "2", "--seconds", "120", "--hidden", "16,16",
           "--out", str(out), "--no-progress"]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    deadline = time.monotonic() + 60
    while time.monotonic() < deadline:
        workers = _workers_of(proc.pid)
        if len(workers) == 2 and (not pushing or _updates_logged(out) > 0):
            return proc, workers
        time.sleep(0.2)
    proc.kill()
    raise AssertionError(f"training did not start: {proc.communicate()}")


def _updates_logged(out: Path) -> float:
    """The last ``updates`` value TorchRL's CSV logger wrote (0 before the first log)."""
    for log in out.rglob("updates.csv"):
        lines = log.read_text().splitlines()
        if lines:
            return float(lines[-1].split(",")[1])
    return 0.0


def _gone(pids: list[int], within: float) -> bool:
    deadline = time.monotonic() + within
    while time.monotonic() < deadline:
        if not any(_alive(p) for p in pids):
            return True
        time.sleep(0.1)
    return False


@pytest.mark.skipif(not LINUX, reason="reads worker processes from /proc")
@pytest.mark.parametrize("signals", [(signal.SIGTERM,), (signal.SIGHUP,),
                                     (signal.SIGINT, signal.SIGINT)],
                         ids=["SIGTERM", "SIGHUP", "SIGINT-twice"])
def test_a_stop_signal_saves_a_checkpoint_and_leaves_no_orphans(signals, tmp_path):
    proc, workers = _start_training(tmp_path)
    for sig in signals:
        proc.send_signal(sig)
        time.sleep(0.05)
    out, err = proc.communicate(timeout=30)
    assert proc.returncode == 128 + signals[0], (out, err)
    assert f"stopped by {signal.Signals(signals[0]).name}" in out
    data = load_checkpoint(tmp_path / "checkpoint.pt")
    assert data["counters"]["updates"] > 0
    assert _gone(workers, within=5)


@pytest.mark.skipif(not LINUX, reason="reads worker processes from /proc")
@pytest.mark.parametrize("pushing", [True, False], ids=["while-training", "during-start-up"])
def test_workers_exit_when_the_parent_is_killed(pushing, tmp_path):
    # during start-up a worker is still importing torch: the kernel kills it all the same once
    # it is bound, and one killed before that (spawn imports the parent's main module, the
    # CLI, first) exits when it gets there. On a loaded machine that import alone took over
    # 10 s (a fresh-clone CI run beside two other jobs on 2 cores), hence 30 s.
    proc, workers = _start_training(tmp_path, pushing=pushing)
    proc.kill()
    proc.wait(timeout=10)
    assert _gone(workers, within=30), [p for p in workers if _alive(p)]


# -- 4. resume keeps the saved recipe and options ---------------------------------------
def _train_cartpole(out: Path, *extra: str) -> int:
    return main(["train", "gym", "id=CartPole-v1", "num_envs=4", "--workers", "1",
                 "--frames", "600", "--hidden", "16,16", "--out", str(out), "--no-progress",
                 *extra])


def test_resume_keeps_the_saved_options_and_logs_overrides(tmp_path, capsys):
    run = tmp_path / "run"
    assert _train_cartpole(run, "--n-steps", "10", "--gamma", "0.98") == 0
    ckpt = run / "checkpoint.pt"
    capsys.readouterr()
    assert main(["train", "gym", "--resume", str(ckpt), "--frames", "1200", "--lr", "5e-4",
                 "--out", str(run), "--no-progress"]) == 0
    out = capsys.readouterr().out
    assert "resume: lr 0.001 -> 0.0005 (command line)" in out
    data = load_checkpoint(ckpt)
    assert data["config"]["n_steps"] == 10 and data["config"]["gamma"] == 0.98
    assert data["config"]["lr"] == 5e-4 and data["config"]["total_frames"] == 1200
    assert data["meta"]["nets"]["hidden"] == [16, 16]  # the saved recipe, not the default
    assert data["counters"]["frames"] >= 1200


@pytest.mark.parametrize("argv,pattern", [
    (["roundabout", "--style"], "was trained on env 'gym', not 'roundabout'"),
    (["gym", "num_envs=8"], r"env option num_envs=8 differs from the checkpoint's \(num_envs 4\)"),
    (["gym", "--style"], r"style flags ask for transforms \[\['style'"),
    (["gym", "--hidden", "32,32"], r"--hidden asks for nets hidden=\[32, 32\]"),
])
def test_resume_refuses_a_contradicting_command_line(argv, pattern, tmp_path, capsys):
    run = tmp_path / "run"
    assert _train_cartpole(run) == 0
    capsys.readouterr()
    assert main(["train", *argv, "--resume", str(run / "checkpoint.pt"), "--frames", "1200",
                 "--no-progress", "--out", str(tmp_path / "other")]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1
    assert pytest.importorskip("re").search(pattern, err), err


# -- 5. no lost work ---------------------------------------------------------------------
def test_periodic_checkpoints_hold_counters_and_optimiser_steps_of_one_instant(
        tmp_path, monkeypatch):
    saved = []

    def spy(path, payload):
        saved.append(payload)
        return real(path, payload)

    real = trainer_mod.save_checkpoint
    monkeypatch.setattr(trainer_mod, "save_checkpoint", spy)
    trainer = A3C(cartpole, mlp_actor_critic, _config(total_frames=10**9, max_seconds=4,
                                                      checkpoint_interval=0.3),
                  output_dir=tmp_path, progress=False)
    result = trainer.train()
    assert len(saved) >= 5  # about every 0.3 s over 4 s (workers start in ~2 s), plus the last
    for payload in saved:
        steps = {int(s["step"]) for s in payload["optimizers"][""]["state"].values()}
        assert steps == {payload["counters"]["updates"]}
    assert saved[-1]["counters"]["updates"] == result.updates


@pytest.mark.parametrize("make_out", [
    lambda tmp: tmp.joinpath("a-file").write_text("x") and tmp / "a-file",
    lambda tmp: tmp.joinpath("a-file").write_text("x") and tmp / "a-file" / "run",
], ids=["out-is-a-file", "out-under-a-file"])
def test_an_unusable_output_folder_fails_before_any_worker_starts(make_out, tmp_path, capsys):
    out = make_out(tmp_path)
    start = time.monotonic()
    assert _train_cartpole(out) == 2
    assert time.monotonic() - start < 10
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "output folder" in err and str(out) in err
    assert not multiprocessing.active_children()


def test_a_full_disk_is_a_one_line_error_and_keeps_the_old_checkpoint(tmp_path, monkeypatch,
                                                                      capsys):
    run = tmp_path / "run"
    assert _train_cartpole(run) == 0
    before = (run / "checkpoint.pt").read_bytes()

    def full(*args, **kwargs):
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(checkpoint_mod.torch, "save", full)
    capsys.readouterr()
    assert _train_cartpole(run) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "No space left on device" in err
    assert (run / "checkpoint.pt").read_bytes() == before
    assert not [p for p in run.iterdir() if p.name.endswith(".tmp")]


# -- 7. one-line errors ------------------------------------------------------------------
def test_damaged_checkpoints_are_one_line_errors(tmp_path, capsys):
    run = tmp_path / "run"
    assert _train_cartpole(run) == 0
    data = torch.load(run / "checkpoint.pt", weights_only=True)
    cases = {}
    for seed in range(8):  # torch trips over random bytes in many ways: each is one message
        (tmp_path / f"random{seed}.pt").write_bytes(random.Random(seed).randbytes(4096))
        cases[f"random{seed}.pt"] = "not a microtraffic checkpoint"
    torch.save({"format": FORMAT, "nets": data["nets"]}, tmp_path / "missing.pt")
    cases["missing.pt"] = "is damaged: its 'optimizers' entry is missing"
    data["meta"]["nets"]["hidden"] = [32, 32]  # the recipe now builds other shapes
    torch.save(data, tmp_path / "shapes.pt")
    cases["shapes.pt"] = "weights do not fit these nets"
    torch.save({"format": FORMAT, "obj": A3CConfig}, tmp_path / "pickled.pt")
    cases["pickled.pt"] = "holds pickled Python objects"
    capsys.readouterr()
    for name, pattern in cases.items():
        assert main(["evaluate", str(tmp_path / name), "--episodes", "2"]) == 2, name
        err = capsys.readouterr().err
        assert err.count("\n") == 1 and pattern in err, (name, err)
        assert "weights_only" not in err  # never the advice to unpickle an untrusted file
    assert main(["train", "gym", "--resume", str(tmp_path / "shapes.pt"),
                 "--no-progress", "--out", str(tmp_path / "o")]) == 2
    assert "do not fit" in capsys.readouterr().err


def test_multi_agent_weights_of_another_observation_are_a_one_line_error():
    """TorchRL's multi-agent nets keep their weights in a TensorDict, whose mismatch is a
    ValueError per nesting level: the message names the sizes, in one line."""
    from torchrl.modules import MultiAgentMLP

    from microtraffic.a3c.checkpoint import load_nets

    def net(n_in):
        return MultiAgentMLP(n_agent_inputs=n_in, n_agent_outputs=3, n_agents=4,
                             centralized=False, share_params=True, num_cells=[8])

    with pytest.raises(ValueError) as err:
        load_nets(net(6), net(5).state_dict(), "nets of 'car'")
    message = str(err.value)
    assert message.startswith("nets of 'car': the checkpoint's weights do not fit these nets")
    assert "(6) must match the size of tensor b (5)" in message and "\n" not in message


def test_an_unknown_or_missing_logger_is_refused_before_training(capsys, monkeypatch):
    with pytest.raises(SystemExit) as exit_:
        main(["train", "gym", "id=CartPole-v1", "--logger", "foo"])
    assert exit_.value.code == 2
    assert "invalid choice: 'foo'" in capsys.readouterr().err
    with pytest.raises(ValueError, match="unknown logger 'foo'"):
        A3C(cartpole, mlp_actor_critic, _config(), logger="foo")
    import importlib.util

    real = importlib.util.find_spec
    monkeypatch.setattr(importlib.util, "find_spec",
                        lambda name, *a: None if name == "tensorboard" else real(name, *a))
    with pytest.raises(ValueError, match=r"needs the 'tensorboard' package: pip install "
                                         r"'microtraffic\[tensorboard\]'"):
        A3C(cartpole, mlp_actor_critic, _config(), logger="tensorboard")


def _partial(fn, **kw):
    import functools

    return functools.partial(fn, **kw)
