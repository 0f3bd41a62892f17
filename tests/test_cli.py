"""The command line: train, then evaluate the checkpoint it wrote."""

from __future__ import annotations

import re

import torch

from microtraffic.cli import main


def test_train_then_evaluate(tmp_path, capsys):
    out = tmp_path / "run"
    code = main(["train", "gym", "id=CartPole-v1", "num_envs=4", "--workers", "2",
                 "--frames", "3000", "--hidden", "16,16", "--out", str(out), "--no-progress"])
    assert code == 0
    text = capsys.readouterr().out
    assert re.search(r"done: \d+ frames", text)
    ckpt = out / "checkpoint.pt"
    meta = torch.load(ckpt, weights_only=True)["meta"]
    assert meta["env"] == {"name": "gym", "kwargs": {"id": "CartPole-v1", "num_envs": 4},
                           "transforms": []}
    csvs = {p.stem for p in (out / "logs").rglob("*.csv")}  # TorchRL CSV logger
    assert {"episode_return", "frames_per_second", "loss_objective", "loss_critic"} <= csvs
    assert main(["evaluate", str(ckpt), "--episodes", "4"]) == 0
    text = capsys.readouterr().out
    m = re.search(r"return ([\d.]+) \+/- ([\d.]+) over 4 episodes", text)
    assert m and float(m.group(1)) >= 8  # a CartPole episode lasts at least 8 steps


def test_bad_input_is_a_clear_error(tmp_path, capsys):
    assert main(["train", "gym", "id=CartPole-v1", "--n-steps", "0", "--frames", "10",
                 "--no-progress", "--out", str(tmp_path)]) == 2
    assert "n_steps=0" in capsys.readouterr().err
    assert main(["evaluate", str(tmp_path / "none.pt")]) == 2
    assert "no checkpoint" in capsys.readouterr().err
    assert main(["train", "gym", "id=NoSuchEnv-v0", "--frames", "10", "--no-progress"]) == 2
    assert "unknown gymnasium id 'NoSuchEnv-v0'" in capsys.readouterr().err


def test_evaluate_on_another_registered_env(tmp_path, capsys):
    """--env-name: the pretrained roundabout drivers on the intersection (same groups and
    specs), the checkpoint's kwargs the intersection takes, IDM as the baseline column."""
    import json

    report = tmp_path / "report"
    assert main(["evaluate", "--pretrained", "--env-name", "intersection", "--steps", "60",
                 "--sweep", "aggressiveness=0.5", "--report", str(report), "--no-gif"]) == 0
    err = capsys.readouterr().err
    assert "intersection does not take the checkpoint's" in err and "num_envs" in err
    data = json.loads((report / "metrics.json").read_text())
    assert data["meta"]["env"] == "intersection"
    rows = data["sweeps"]["aggressiveness"]
    assert set(rows) == {"learned", "idm"}
    assert main(["evaluate", "--pretrained", "--env-name", "nowhere"]) == 2
    assert "nowhere" in capsys.readouterr().err


def test_a_pretrained_sweep_writes_its_report_under_the_working_folder(tmp_path, monkeypatch,
                                                                      capsys):
    """Not into the installed package, where the shipped model lives."""
    from microtraffic.pretrained import pretrained_path

    package = pretrained_path().parent
    before = set(package.iterdir())
    monkeypatch.chdir(tmp_path)
    assert main(["evaluate", "--pretrained", "--steps", "20", "--num-envs", "2", "--no-idm",
                 "--sweep", "aggressiveness=0.5", "--no-gif"]) == 0
    assert "report: runs/pretrained/report" in capsys.readouterr().out
    assert (tmp_path / "runs" / "pretrained" / "report" / "metrics.json").is_file()
    assert set(package.iterdir()) == before
