"""Plugin discovery through entry points: a real installed package, a broken one, bad names."""

from __future__ import annotations

import pytest
from torchrl.envs import EnvBase, RewardScaling

from microtraffic import envs, plugins, transforms
from microtraffic.cli import main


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
