"""The third-party plugin package ``plugins/microtraffic-heavy-vehicles``, installed for real.

Its entry points (``truck``, ``t_junction``, ``comfort``) are found after ``pip install`` and
gone after ``pip uninstall``; with it, cars and trucks train together with one global net per
typology (Algorithm 5). The package is left installed at the end if it was at the start.
"""

from __future__ import annotations

import functools
import importlib
import importlib.metadata as md
import site
import subprocess
import sys
import sysconfig
from pathlib import Path

import pytest
import torch
from torchrl.envs.utils import check_env_specs

from microtraffic import plugins
from microtraffic.a3c import A3C, A3CConfig
from microtraffic.envs import make, make_with_transforms
from microtraffic.envs.traffic import resolve_typology
from microtraffic.nets import traffic_actor_critic

DIST = "microtraffic-heavy-vehicles"
PACKAGE = Path(__file__).resolve().parents[1] / "plugins" / DIST
OURS = {plugins.AGENT_TYPES: "truck", plugins.ENVS: "t_junction", plugins.TRANSFORMS: "comfort"}


_UNINSTALLED_PROBE = f"""
from microtraffic import plugins
from microtraffic.envs import make
ours = {OURS!r}
if not any(name in plugins.names(group) for group, name in ours.items()):
    print("none-registered")
try:
    make("t_junction")
except plugins.UnknownPluginError as err:
    if "available:" in str(err) and "roundabout" in str(err):
        print("unknown-env")
try:
    make("roundabout", typologies={{"car": 2, "truck": 1}})
except ValueError as err:
    if "unknown typology 'truck'" in str(err) and "car" in str(err):
        print("unknown-typology")
try:
    import microtraffic_heavy_vehicles
except ModuleNotFoundError:
    print("not-importable")
if make("roundabout", typologies={{"car": 2}}).groups == ["car"]:
    print("car-only-ok")
"""


def _pip(*args: str) -> None:
    subprocess.run([sys.executable, "-m", "pip", "--disable-pip-version-check", "-q", *args],
                   check=True)


def _installed() -> bool:
    try:
        md.distribution(DIST)
    except md.PackageNotFoundError:
        return False
    return True


def _install() -> None:
    _pip("install", "--no-deps", "--no-build-isolation", "--no-index", "-e", str(PACKAGE))
    # an editable install is a .pth file, which an interpreter reads only at start-up: read it
    # now, as a fresh interpreter would, so this one can import the package
    site.addsitedir(sysconfig.get_path("purelib"))
    importlib.invalidate_caches()


def _uninstall() -> None:
    _pip("uninstall", "-y", DIST)
    importlib.invalidate_caches()


@pytest.fixture(scope="module")
def heavy() -> str:
    """The plugin package installed for this module; restored to its prior state afterwards."""
    was_installed = _installed()
    if not was_installed:
        _install()
    yield DIST
    if _installed() and not was_installed:
        _uninstall()
    elif was_installed and not _installed():
        _install()


def _registered() -> dict[str, bool]:
    return {group: name in plugins.names(group) for group, name in OURS.items()}


def test_entry_points_found_when_installed_and_gone_when_uninstalled(heavy):
    assert _registered() == dict.fromkeys(OURS, True)
    ours = [p for p in plugins.list_plugins() if p.distribution == heavy]
    assert {(p.group, p.name) for p in ours} == set(OURS.items())
    assert all(p.error is None for p in ours), ours
    assert resolve_typology("truck").params.length > resolve_typology("car").params.length

    _uninstall()
    try:
        # a fresh interpreter: an editable install put the package's src folder on this one's
        # sys.path at start-up, and the build's egg-info there would still be found here
        out = subprocess.run([sys.executable, "-c", _UNINSTALLED_PROBE], capture_output=True,
                             text=True, timeout=120)
        assert out.returncode == 0, out.stdout + out.stderr
        assert out.stdout.split() == ["none-registered", "unknown-env", "unknown-typology",
                                      "not-importable", "car-only-ok"], out.stdout
    finally:
        _install()
    assert _registered() == dict.fromkeys(OURS, True)


def test_new_env_and_comfort_transform_pass_check_env_specs(heavy):
    env = make("t_junction", num_envs=2, typologies={"car": 2, "truck": 2}, seed=0)
    check_env_specs(env)
    assert env.groups == ["car", "truck"]
    assert env.typologies["truck"].actions != env.typologies["car"].actions

    styled = make_with_transforms("roundabout", [("style", {}), ("comfort", {})], num_envs=2,
                                  typologies={"car": 2, "truck": 1}, seed=0)
    check_env_specs(styled)
    plain = make("roundabout", num_envs=2, typologies={"car": 2, "truck": 1}, seed=0)
    for g in ("car", "truck"):
        width = plain.observation_spec[g, "observation"].shape[-1]
        assert styled.observation_spec[g, "observation"].shape[-1] == width + 3  # 2 style + 1
        assert (g, "comfort_weight") in styled.observation_spec.keys(True)
    td = styled.rollout(30, break_when_any_done=False)
    weights = td["next", "truck", "comfort_weight"]
    lo, hi = 0.0, 0.05
    assert bool(((weights >= lo) & (weights <= hi)).all())


def test_cars_and_trucks_train_with_one_global_net_per_typology(heavy):
    factory = functools.partial(make, "roundabout", num_envs=4,
                                typologies={"car": 4, "truck": 2}, seed=0)
    config = A3CConfig(num_workers=2, n_steps=5, total_frames=400, log_interval=0.2, seed=0,
                       checkpoint_interval=None)
    trainer = A3C(factory, traffic_actor_critic, config, progress=False, logger=None)
    assert set(trainer.global_nets) == {"car", "truck"}
    car, truck = trainer.global_nets["car"], trainer.global_nets["truck"]
    assert not {id(p) for p in car.parameters()} & {id(p) for p in truck.parameters()}
    assert trainer.optimizers["car"] is not trainer.optimizers["truck"]
    before = {g: [p.detach().clone() for p in n.parameters()]
              for g, n in trainer.global_nets.items()}

    result = trainer.train()

    assert result.updates > 0 and sum(result.worker_updates.values()) == result.updates
    for g, net in trainer.global_nets.items():
        changed = [not torch.equal(b, p) for b, p in zip(before[g], net.parameters())]
        assert all(changed), (g, changed)
        steps = {int(trainer.optimizers[g].state[p]["step"]) for p in net.parameters()}
        assert steps == {result.updates}, (g, steps)  # each group's optimiser: every update
        opt_params = {id(p) for grp in trainer.optimizers[g].param_groups for p in grp["params"]}
        assert opt_params == {id(p) for p in net.parameters()}  # and only its own net


def test_a_broken_plugin_is_reported_and_does_not_hide_the_heavy_vehicles(heavy, test_plugin):
    infos = {(p.group, p.name): p for p in plugins.list_plugins()}
    broken = infos[plugins.ENVS, "broken"]
    assert broken.distribution == test_plugin and broken.error
    with pytest.raises(plugins.PluginLoadError, match=rf"'broken'.*{test_plugin}"):
        make("broken")
    for group, name in OURS.items():
        assert infos[group, name].distribution == heavy and infos[group, name].error is None
    env = make("t_junction", num_envs=1, typologies={"truck": 1}, seed=0)
    assert env.typologies["truck"].params.length == 10.0
