"""Plugin discovery through entry points: real installed packages, a broken one, bad names,
name clashes, type checks and factory keyword arguments."""

from __future__ import annotations

import importlib
import importlib.metadata as md
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
from torchrl.envs import EnvBase, RewardScaling

from microtraffic import envs, plugins, transforms
from microtraffic.agents import Typology
from microtraffic.cli import main
from microtraffic.envs.traffic import TrafficEnv, make_roundabout, resolve_typology
from microtraffic.sim.world import WorldConfig


def test_builtin_gym_is_registered_by_our_own_distribution():
    info = {(i.group, i.name): i for i in plugins.list_plugins()}
    gym = info[(plugins.ENVS, "gym")]
    assert gym.distribution == "microtraffic" and gym.error is None
    env = envs.make("gym", id="CartPole-v1", num_envs=3)
    assert isinstance(env, EnvBase) and tuple(env.batch_size) == (3,)


def test_installed_plugin_is_discovered(test_plugin):
    assert "counting" in envs.available()
    env = envs.make("counting", max_steps=3)
    assert isinstance(env, EnvBase)
    assert env.rollout(10)["next", "done"][-1].all()  # the plugin's own env, ending at 3
    t = transforms.make("scale_reward", scale=3.0)
    assert isinstance(t, RewardScaling) and float(t.scale) == 3.0
    info = {(i.group, i.name): i for i in plugins.list_plugins()}
    assert info[(plugins.ENVS, "counting")].distribution == test_plugin


def test_broken_plugin_is_reported_and_hides_nothing(test_plugin):
    info = {(i.group, i.name): i for i in plugins.list_plugins()}
    broken = info[(plugins.ENVS, "broken")]
    assert broken.distribution == test_plugin
    assert "broken on purpose" in broken.error
    assert info[(plugins.ENVS, "counting")].error is None
    with pytest.raises(plugins.PluginLoadError, match=r"'broken'.*mt-test-plugin.*on purpose"):
        envs.make("broken")
    assert isinstance(envs.make("counting"), EnvBase)  # the others keep working


def test_unknown_name_lists_available(test_plugin):
    with pytest.raises(plugins.UnknownPluginError, match=r"'nope'.*available: .*counting.*gym"):
        envs.make("nope")
    with pytest.raises(plugins.UnknownPluginError, match="scale_reward"):
        transforms.make("nope")
    with pytest.raises(ValueError, match="unknown plugin group"):
        plugins.names("microtraffic.nothing")


def test_cli_lists_plugins(test_plugin, capsys):
    assert main(["plugins"]) == 0
    out = capsys.readouterr().out
    assert "microtraffic.envs" in out and "counting" in out and test_plugin in out
    assert "BROKEN" in out and "broken on purpose" in out
    assert main(["train", "nope", "--frames", "10", "--no-progress"]) == 2


# ------------------------------------------------------------------ a second plugin: name clashes

CLASH_DIST = "mt-clash-plugin"


@pytest.fixture(scope="module")
def clash_dir(tmp_path_factory) -> Path:
    """``mt-clash-plugin`` pip-installed into a folder of its own, removed afterwards.

    Not into the environment: while it is found, ``roundabout`` and ``car`` clash, which would
    break any other test (or process) building a roundabout meanwhile. Tests put the folder on
    ``sys.path`` only for as long as they run.
    """
    target = tmp_path_factory.mktemp("clash") / "site"
    subprocess.run([sys.executable, "-m", "pip", "--disable-pip-version-check", "-q", "install",
                    "--no-deps", "--no-build-isolation", "--no-index", "--target", str(target),
                    str(Path(__file__).parent / "fixtures" / "mt_clash_plugin")], check=True)
    yield target
    shutil.rmtree(target)
    importlib.invalidate_caches()


@pytest.fixture
def clash(clash_dir, monkeypatch) -> str:
    monkeypatch.syspath_prepend(str(clash_dir))  # also invalidates the import caches
    yield CLASH_DIST
    monkeypatch.undo()
    importlib.invalidate_caches()


def test_a_clashing_name_is_listed_twice_and_refused_by_name(clash):
    rows = [i for i in plugins.list_plugins() if (i.group, i.name) == (plugins.ENVS, "roundabout")]
    assert sorted(i.distribution for i in rows) == ["microtraffic", clash]
    for row in rows:
        other = next(r for r in rows if r is not row)
        assert row.clash == (f"{other.distribution} {other.version} ({other.value})",)
        assert row.status.startswith("CLASH: also registered by") and row.error is None
    assert plugins.names(plugins.ENVS).count("roundabout") == 1
    pattern = (r"'roundabout'.*registered by 2 distributions: microtraffic .*"
               r"\(microtraffic\.envs\.traffic:make_roundabout\); mt-clash-plugin 0\.0\.2 "
               r"\(mt_clash_plugin:make_roundabout\)")
    with pytest.raises(plugins.PluginConflictError, match=pattern):
        plugins.load(plugins.ENVS, "roundabout")
    with pytest.raises(plugins.PluginConflictError, match=pattern):
        envs.make("roundabout", num_envs=1)  # the built-in is not replaced silently
    with pytest.raises(plugins.PluginConflictError, match=r"'car'.*microtraffic.*mt-clash-plugin"):
        resolve_typology("car")
    assert isinstance(envs.make("gym", id="CartPole-v1"), EnvBase)  # other names unaffected


def test_cli_lists_both_registrations_of_a_clash(clash, capsys):
    assert main(["plugins"]) == 0
    lines = [ln for ln in capsys.readouterr().out.splitlines() if " roundabout " in ln]
    assert len(lines) == 2 and any("microtraffic " in ln for ln in lines)
    assert any(clash in ln for ln in lines)


def test_the_same_distribution_seen_twice_is_not_a_clash(clash_dir, tmp_path, monkeypatch):
    copy = tmp_path / "site-again"
    shutil.copytree(clash_dir, copy)
    monkeypatch.syspath_prepend(str(clash_dir))
    monkeypatch.syspath_prepend(str(copy))
    assert len(plugins.registrations(plugins.ENVS)["strict"]) == 1
    assert isinstance(envs.make("strict"), EnvBase)
    # the registry's own de-duplication, whatever importlib.metadata does about it
    real = md.entry_points
    monkeypatch.setattr(md, "entry_points", lambda **kw: [*real(**kw), *real(**kw)])
    assert [i.name for i in plugins.list_plugins((plugins.ENVS,))].count("strict") == 1
    assert isinstance(envs.make("strict"), EnvBase)


def test_the_clash_plugin_is_gone_without_its_folder():
    assert "strict" not in envs.available()
    assert [i.distribution for i in plugins.list_plugins() if i.name == "roundabout"] == [
        "microtraffic"]


def test_load_checks_what_it_loads(clash):
    with pytest.raises(TypeError, match="agent type 'bogus' is a str, expected a Typology"):
        resolve_typology("bogus")
    with pytest.raises(TypeError, match="agent type 'bogus' is a str, expected a Typology"):
        plugins.load(plugins.AGENT_TYPES, "bogus", expect=Typology)
    with pytest.raises(TypeError, match="'not_callable' is a int, expected a callable returning"
                                        " a torchrl EnvBase"):
        envs.make("not_callable")
    with pytest.raises(ValueError, match="unknown typology 'nope'.*car"):
        resolve_typology("nope")
    with pytest.raises(plugins.UnknownPluginError, match="no plugin named 'nope'"):
        plugins.load(plugins.AGENT_TYPES, "nope", expect=Typology)


# ------------------------------------------------------------------ factory keyword arguments


def test_an_unknown_env_or_transform_kwarg_is_a_value_error_listing_the_accepted():
    with pytest.raises(ValueError, match=r"unknown keyword argument 'num_envz' for env plugin "
                                         r"'roundabout' \(did you mean 'num_envs'\?\); "
                                         r"accepted: .*danger_time.*num_envs"):
        envs.make("roundabout", num_envz=4)
    with pytest.raises(ValueError, match=r"'rangez' for transform plugin 'style' \(did you mean "
                                         r"'ranges'\?\); accepted: draws, fixed, groups, .*ranges"):
        transforms.make("style", rangez={"aggressiveness": (0.0, 1.0)})
    with pytest.raises(ValueError, match=r"'foo' for env plugin 'gym'; accepted: device, id, "
                                         r"num_envs, seed, and those of CartPoleEnv.__init__\(\)"):
        envs.make("gym", id="CartPole-v1", foo=1)  # reached through gymnasium.make
    env = envs.make("roundabout", num_envs=2, lane_width=3.5)  # popped names still pass
    assert tuple(env.batch_size) == (2,)


def test_kwargs_are_checked_from_the_signature_or_a_declaration(clash):
    with pytest.raises(ValueError, match=r"'max_stepz' for env plugin 'strict' \(did you mean "
                                         r"'max_steps'\?\); accepted: max_steps, seed$"):
        envs.make("strict", max_stepz=3)
    with pytest.raises(ValueError, match=r"arguments 'a', 'b' for env plugin 'declared'; "
                                         r"accepted: max_steps$"):
        envs.make("declared", a=1, b=2)
    assert isinstance(envs.make("strict", max_steps=3, seed=0), EnvBase)
    assert isinstance(envs.make("declared", max_steps=3), EnvBase)
    with pytest.raises(TypeError, match="unexpected keyword argument 'max_stepz'"):
        envs.make("buggy", max_steps=3)  # the plugin's own bug keeps its TypeError


def test_forwarded_kwargs_follow_the_factory_into_its_target():
    names = plugins.forwarded_kwargs(make_roundabout, TrafficEnv, WorldConfig,
                                     extra=("lane_width", "angles"))
    assert {"num_envs", "radius", "danger_time", "seed", "lane_width", "angles"} <= set(names)
    assert set(names) == set(make_roundabout.accepted_kwargs)  # what the built-in declares
    assert "layout" not in names and "self" not in names  # the factory passes those itself

    def factory(**kwargs):
        return kwargs

    assert plugins.accepted_kwargs(factory) is None
    factory.accepted_kwargs = "max_steps"
    with pytest.raises(TypeError, match="must be a collection of names, got 'max_steps'"):
        plugins.accepted_kwargs(factory)
