"""The shipped deployment profiles (deploy/profiles/*.yaml) load, name only registered
services, and every service's merged settings validate against its own Settings class. No
processes, no Zenoh sessions."""

from __future__ import annotations

from pathlib import Path

import pytest

from octodiff.services.base import SERVICES, service_class
from octodiff.services.runner import PROFILES_DIR, load_profile

EXPECTED = {
    "laptop": ["ingest", "mapper", "comparator", "clusterer", "worldmodel", "viz"],
    "robot": ["ingest", "mapper", "comparator", "clusterer"],
    "robot-threads": ["ingest", "mapper", "comparator", "clusterer"],
    "planner": ["worldmodel"],
    "server": ["worldmodel", "viz"],
}


def test_every_profile_file_is_covered() -> None:
    assert sorted(p.stem for p in PROFILES_DIR.glob("*.yaml")) == sorted(EXPECTED)


@pytest.mark.parametrize("name", sorted(EXPECTED))
def test_profile_loads_and_settings_validate(name: str) -> None:
    prof = load_profile(name)
    assert [s.name for s in prof.services] == EXPECTED[name]
    assert prof.description
    assert prof.common.get("zenoh_config") and Path(prof.common["zenoh_config"]).is_file()
    for spec in prof.services:
        assert spec.name in SERVICES
        cls = service_class(spec.name)
        settings = cls.Settings.load(None, **prof.service_settings(spec))
        assert isinstance(settings, cls.Settings)
        svc = cls(settings)  # scope and initial params check out (no session opened)
        assert svc.instance_name == spec.label
        if cls.scope_kind == "robot":
            assert svc.scope == prof.common["robot"] or svc.scope == spec.settings["robot"]


def test_profile_topology() -> None:
    laptop, robot, server = (load_profile(n) for n in ("laptop", "robot", "server"))
    assert laptop.router is None and robot.router is None
    assert server.router is not None and server.router.listen == ["tcp/0.0.0.0:7447"]
    assert server.router.config is not None and server.router.config.is_file()
    assert Path(laptop.common["zenoh_config"]).name == "laptop.json5"
    assert Path(robot.common["zenoh_config"]).name == "robot.json5"
    assert Path(server.common["zenoh_config"]).name == "server.json5"
    comp = next(s for s in robot.services if s.name == "comparator")
    assert robot.service_settings(comp)["model_file"]  # a placeholder the operator sets
    wm = next(s for s in laptop.services if s.name == "worldmodel")
    assert laptop.service_settings(wm)["robot"] == "worldmodel"
