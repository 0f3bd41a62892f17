"""Recipes are data: the shipped main-job recipe, files given by path, flags that override."""

from __future__ import annotations

import pytest

from microtraffic import envs, recipes
from microtraffic.a3c import load_checkpoint
from microtraffic.cli import main


def test_the_shipped_roundabout_recipe_is_the_main_job():
    assert "roundabout" in recipes.available_recipes()
    r = recipes.load_recipe("roundabout")
    assert r["env"]["name"] == "roundabout"
    assert r["env"]["kwargs"] == {
        "num_envs": 64, "typologies": {"car": 8}, "dt": 0.4, "max_vehicle_steps": 150,
        "danger_time": 4.0, "layouts": 16, "leader_braking": True,
        "draw": {"arms": [3, 5], "radius": [10.0, 25.0], "arm_length": [30.0, 60.0],
                 "angle_jitter": 15.0, "demand": [720.0, 1440.0]}}
    assert r["env"]["transforms"] == [["style", {"weights": {"crash": 5.0, "slow": 0.02}}]]
    assert r["a3c"] == {"num_workers": 2, "n_steps": 10, "gamma": 0.98, "lr": 0.002, "seed": 0}
    assert r["budget"] == {"seconds": 240}


def test_train_with_a_recipe_and_flags_that_override_it(tmp_path):
    out = tmp_path / "run"
    assert main(["train", "--recipe", "roundabout", "--env", "num_envs=2", "--workers", "1",
                 "--frames", "200", "--seed", "5", "--out", str(out), "--no-progress"]) == 0
    data = load_checkpoint(out / "checkpoint.pt")
    assert data["meta"]["recipe"] == "roundabout"
    assert data["meta"]["env"]["kwargs"]["num_envs"] == 2  # --env overrides the recipe
    assert data["meta"]["env"]["kwargs"]["danger_time"] == 4.0  # the rest is the recipe's
    assert data["meta"]["env"]["transforms"] == [
        ["style", {"weights": {"crash": 5.0, "slow": 0.02}}]]
    c = data["config"]
    assert (c["n_steps"], c["gamma"], c["num_workers"], c["seed"]) == (10, 0.98, 1, 5)
    assert (c["total_frames"], c["max_seconds"]) == (200, None)  # a budget flag replaces its


def test_a_recipe_file_by_path(tmp_path):
    path = tmp_path / "cartpole.toml"
    path.write_text('[env]\nname = "gym"\n[env.kwargs]\nid = "CartPole-v1"\nnum_envs = 4\n'
                    '[nets]\nhidden = [16, 16]\n[a3c]\nn_steps = 7\nnum_workers = 1\n'
                    '[budget]\nframes = 300\n')
    out = tmp_path / "run"
    assert main(["train", "--recipe", str(path), "--out", str(out), "--no-progress"]) == 0
    data = load_checkpoint(out / "checkpoint.pt")
    assert data["meta"]["nets"]["hidden"] == [16, 16] and data["config"]["n_steps"] == 7
    assert data["counters"]["frames"] >= 300


@pytest.mark.parametrize("text,pattern", [
    ('[env]\nname = "gym"\n[trainer]\nx = 1\n', r"unknown section\(s\) \['trainer'\]"),
    ('[env]\nname = "gym"\n[a3c]\nnsteps = 3\n', r"unknown \[a3c\] option\(s\) \['nsteps'\]"),
    ('[env]\nname = "gym"\n[budget]\nminutes = 3\n', r"unknown \[budget\] key\(s\) \['minutes'\]"),
    ('[env]\nname = "gym"\n[nets]\nfilm = true\n', r"unknown \[nets\] key\(s\) \['film'\]"),
    ('[env]\nkwargs = {}\n', r"\[env\] needs a name"),
    ('[env\nname = "gym"\n', "is not valid TOML"),
])
def test_bad_recipes_are_named(text, pattern, tmp_path):
    path = tmp_path / "bad.toml"
    path.write_text(text)
    with pytest.raises(ValueError, match=pattern):
        recipes.load_recipe(path)


def test_bad_recipe_use_is_a_one_line_error(capsys):
    assert main(["train", "--recipe", "no-such-recipe"]) == 2
    assert "unknown recipe 'no-such-recipe'; shipped: ['roundabout']" in capsys.readouterr().err
    assert main(["train", "gym", "--recipe", "roundabout"]) == 2
    assert "trains env 'roundabout', not 'gym'" in capsys.readouterr().err
    assert main(["train", "--recipe", "roundabout", "--style"]) == 2
    assert "sets the transforms" in capsys.readouterr().err
    assert main(["train"]) == 2
    assert "needs an env name or --recipe" in capsys.readouterr().err


def test_an_override_to_raster_mode_drops_the_recipes_features_only_options():
    """docs/pretrained.md's raster run (``--env obs_mode=raster`` on the features recipe, whose
    ``leader_braking`` is a feature the raster has none of) builds and trains."""
    kw = recipes.load_recipe("roundabout")["env"]["kwargs"]
    assert kw["leader_braking"] is True
    raster = recipes.override_kwargs("roundabout", kw, {"obs_mode": "raster", "num_envs": 1})
    assert "leader_braking" not in raster and raster["draw"] == kw["draw"]
    env = envs.make("roundabout", **{**raster, "layouts": 1})
    assert ("car", "pixels") in env.observation_spec.keys(True)
    features = recipes.override_kwargs("roundabout", kw, {"obs_mode": "features"})
    assert features["leader_braking"] is True
    # set together with the mode, the option is the user's: the env names the clash
    both = recipes.override_kwargs("roundabout", kw, {"obs_mode": "raster",
                                                      "leader_braking": True, "num_envs": 1})
    with pytest.raises(ValueError, match="leader_braking=True is a feature"):
        envs.make("roundabout", **{**both, "layouts": 1})


def test_an_override_that_names_one_layout_replaces_the_recipes_draw():
    r = recipes.load_recipe("roundabout")
    kw = r["env"]["kwargs"]
    four = recipes.override_kwargs("roundabout", kw, {"arms": 4})
    assert four["arms"] == 4 and "draw" not in four and "layouts" not in four
    assert recipes.override_kwargs("roundabout", kw, {"num_envs": 2})["draw"] == kw["draw"]
    narrower = recipes.override_kwargs("roundabout", kw, {"draw": {"arms": 4}, "radius": 20.0})
    assert narrower["draw"] == {"arms": 4}  # a draw the user sets is theirs: the env refuses it
    checkpoint = {"meta": {"env": r["env"], "nets": r["nets"]}}
    spec = recipes.env_spec_of(checkpoint, radius=20.0, num_envs=1)
    env = recipes.env_factory({"env": spec})()
    assert env.base_env.world.net.num_parts == 1 and env.base_env.world.n_entries == 3


def test_a_style_film_recipe_trains_and_its_checkpoint_evaluates(tmp_path):
    path = tmp_path / "film.toml"
    path.write_text('[env]\nname = "roundabout"\n[env.kwargs]\nnum_envs = 2\n'
                    'typologies = { car = 3 }\n[[env.transforms]]\nname = "style"\n'
                    '[nets]\nhidden = [16, 16]\nstyle_film = true\n'
                    '[a3c]\nn_steps = 5\nnum_workers = 1\n[budget]\nframes = 200\n')
    out = tmp_path / "run"
    assert main(["train", "--recipe", str(path), "--out", str(out), "--no-progress"]) == 0
    data = load_checkpoint(out / "checkpoint.pt")
    assert data["meta"]["nets"]["style_film"] is True
    policy = recipes.load_policy(out / "checkpoint.pt")
    assert any("films" in name for name, _ in policy.actors["car"].named_parameters())
    assert main(["evaluate", str(out / "checkpoint.pt"), "--sweep", "aggressiveness=0,1",
                 "--steps", "20"]) == 0
    bad = recipes.load_recipe(path) | {"nets": {"factory": "raster", "style_film": True}}
    with pytest.raises(ValueError, match="needs the nets factory 'auto' or 'multiagent-mlp'"):
        recipes.nets_factory(bad)
