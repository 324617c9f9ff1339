"""Broken missions: exit code 2 and one line that names the file and the key, never a traceback."""

import subprocess
import sys
from pathlib import Path

import pytest
import yaml

from swarmctl.cli import main
from swarmctl.config import load_mission
from swarmctl.errors import ConfigError
from tests.conftest import MISSIONS

BASE = yaml.safe_load((MISSIONS / "track.yaml").read_text())


def _with(path: str, value):
    doc = yaml.safe_load((MISSIONS / "track.yaml").read_text())
    keys = path.split(".")
    node = doc
    for k in keys[:-1]:
        node = node[k]
    if value is KeyError:
        del node[keys[-1]]
    else:
        node[keys[-1]] = value
    return yaml.safe_dump(doc)


CASES = [
    ("unknown key", _with("formation.radiuss", 3), "formation.radiuss", "unknown key"),
    ("wrong type", _with("controller.kp", "fast"), "controller.kp", "must be a number"),
    ("bool for number", _with("formation.radius", True), "formation.radius", "must be a number"),
    ("nan", _with("controller.kv", float("nan")), "controller.kv", "finite"),
    ("negative radius", _with("formation.radius", -4), "formation.radius", "must be > 0, got -4"),
    ("count mismatch", _with("vehicles.count", 5), "vehicles.initial_positions", "vehicles.count is 5"),
    (
        "disconnected custom graph",
        _with(
            "topology",
            {"kind": "custom", "adjacency": [[0, 1, 0, 0], [1, 0, 0, 0], [0, 0, 0, 1], [0, 0, 1, 0]]},
        ),
        "topology.adjacency",
        "not connected",
    ),
    (
        "directed custom graph",
        _with(
            "topology",
            {"kind": "custom", "adjacency": [[0, 1, 0, 1], [0, 0, 1, 0], [0, 1, 0, 1], [1, 0, 1, 0]]},
        ),
        "topology.adjacency",
        "symmetric",
    ),
    ("theorem 2", _with("controller.kv", 0.05), "controller.kv", "Theorem 2"),
    ("theorem 2 upper", _with("controller.kv", 40), "controller.kv", "Theorem 2"),
    ("unstable inside the paper's interval", _with("controller.kv", 20), "controller.kv", "unstable"),
    ("no excitation", _with("formation.phase_step", 0), "formation.phase_step", "excites the RLSE"),
    ("phase step too large", _with("formation.phase_step", 2.5), "formation.phase_step", "2 pi / 3"),
    ("unknown motion kind", _with("target.motion", {"kind": "teleport"}), "target.motion", "unknown kind"),
    ("missing key", _with("formation.radius", KeyError), "formation.radius", "missing required key"),
    (
        "occlusion id",
        _with("world.occlusions", [{"vehicles": [7], "start": 1, "end": 2}]),
        "world.occlusions[0].vehicles",
        "from 1 to 4",
    ),
    (
        "unknown profile",
        _with("vehicles.profile", "jumbo_jet"),
        "vehicles.profile",
        "unknown vehicle profile",
    ),
    (
        "list index",
        _with("vehicles.initial_positions", [[1, -3], [-3, 1], [-1, "x"], [-2, -1]]),
        "vehicles.initial_positions[2][1]",
        "must be a number",
    ),
    ("fleet id repeated", _with("vehicles.fleet", [{"id": 2}, {"id": 2}]), "vehicles.fleet[1].id", "id 2 is repeated"),
    ("fleet id range", _with("vehicles.fleet", [{"id": 5, "altitude": 3}]), "vehicles.fleet[0].id", "from 1 to 4"),
    (
        "fleet url on some",
        _with("vehicles.fleet", [{"id": 1, "url": "udpin:127.0.0.1:14540"}]),
        "vehicles.fleet",
        "vehicle 2 has none",
    ),
    ("fleet profile", _with("vehicles.fleet", [{"id": 3, "profile": "jumbo"}]), "vehicles.fleet[0].profile", "jumbo"),
    ("fleet mesh", _with("vehicles.fleet", [{"id": 3, "mesh": "nowhere"}]), "vehicles.fleet[0].mesh", "HOST:PORT"),
    ("fleet link", _with("vehicles.fleet", [{"id": 3, "link": "grpc"}]), "vehicles.fleet[0].link", "pymavlink"),
    ("empty file", "", None, "the file is empty"),
    ("not yaml", "name: [unclosed\n  seed: {", None, "not valid YAML"),
    ("not a mapping", "- 1\n- 2\n", None, "must be a mapping"),
    ("duplicate key", "name: a\nname: b\n", None, "duplicate key"),
]


@pytest.mark.parametrize("label,text,key,fragment", CASES, ids=[c[0] for c in CASES])
def test_broken_mission_is_one_clear_line(tmp_path, capsys, label, text, key, fragment):
    path = tmp_path / "broken.yaml"
    path.write_text(text)
    for command in (["check"], ["sim", "--out", str(tmp_path / "run")]):
        code = main([*command, str(path)])
        err = capsys.readouterr().err
        assert code == 2, label
        lines = err.strip().splitlines()
        assert len(lines) == 1, err
        assert lines[0].startswith(f"swarmctl: error: {path}: "), err
        if key:
            assert f": {key}: " in lines[0], err
        assert fragment in lines[0], err
        assert "Traceback" not in err
    assert not (tmp_path / "run").exists()


def test_missing_file(capsys, tmp_path):
    assert main(["check", str(tmp_path / "nope.yaml")]) == 2
    assert capsys.readouterr().err.strip() == f"swarmctl: error: {tmp_path / 'nope.yaml'}: no such file"


def test_allow_unproven_gains_turns_the_error_into_a_warning(tmp_path):
    doc = yaml.safe_load(_with("controller.kv", 40))
    doc["controller"]["allow_unproven_gains"] = True
    path = tmp_path / "m.yaml"
    path.write_text(yaml.safe_dump(doc))
    lm = load_mission(path)
    assert any(key == "controller.kv" for key, _ in lm.warnings)


def test_a_graph_whose_relay_outlasts_phase_max_age_is_refused_with_the_age_it_needs(capsys):
    # offsets 1, 2 at n = 64: diameter 16 steps of relay, 10 kept (the formation breaks: docs/large-swarms.md)
    args = ["check", str(MISSIONS / "swarm64.yaml"), "--set", "topology.offsets=[1, 2]"]
    assert main(args) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith(f"swarmctl: error: {MISSIONS / 'swarm64.yaml'}: formation.phase_max_age: ")
    assert "up to 16 steps old (diameter 16" in err and "at least 1.6 s" in err and "\n" not in err
    assert main([*args, "--set", "formation.phase_max_age=1.6"]) == 0
    # latency and a chunked mesh table age the relayed phases further
    lm = load_mission(MISSIONS / "swarm64.yaml", {"comms": {"mesh": {"phase_chunks_per_step": 1}}})
    assert lm.mission.formation.phase_max_age == 1.0  # diameter 4 + 3 more rounds of 16 entries: 7 <= 10
    with pytest.raises(ConfigError, match=r"up to 11 steps old \(diameter 4 x \(1 \+ latency_steps 1\) \+ 3 more"):
        load_mission(MISSIONS / "swarm64.yaml", {"comms": {"latency_steps": 1, "mesh": {"phase_chunks_per_step": 1}}})


def test_a_short_rlse_memory_is_a_warning_and_the_shipped_missions_have_none():
    lm = load_mission(MISSIONS / "track.yaml", {"estimator": {"rlse": {"forgetting": 0.6}}})
    (warning,) = [msg for key, msg in lm.warnings if key == "estimator.rlse.forgetting"]
    assert "0.125 rad" in warning and "below 0.5" in warning
    for path in sorted(MISSIONS.glob("*.yaml")):
        assert not any(key in ("estimator.rlse.forgetting", "formation.phase_max_age")
                       for key, _ in load_mission(path).warnings), path.name


def test_broken_profile_names_the_profile_file(tmp_path):
    (tmp_path / "vehicles").mkdir()
    (tmp_path / "vehicles" / "wobbly.yaml").write_text(
        "name: wobbly\nautopilot: px4\nmax_speed: -1\nmax_accel: 2\nvelocity_time_constant: 0.2\n"
        "setpoint: velocity\naltitude: 5\n"
    )
    (tmp_path / "missions").mkdir()
    path = tmp_path / "missions" / "m.yaml"
    path.write_text(_with("vehicles.profile", "wobbly"))
    with pytest.raises(ConfigError) as err:
        load_mission(path)
    assert str(err.value) == f"{tmp_path / 'vehicles' / 'wobbly.yaml'}: max_speed: must be > 0, got -1"


def test_shipped_missions_and_profiles_are_valid():
    for path in sorted(MISSIONS.glob("*.yaml")):
        lm = load_mission(path)
        assert lm.mission.steps > 0
    assert {p.stem for p in (MISSIONS.parent / "vehicles").glob("*.yaml")} >= {
        "generic_quad",
        "crazyflie",
        "px4_x500",
    }


def test_a_real_process_prints_no_traceback(tmp_path):
    path = Path(tmp_path) / "bad.yaml"
    path.write_text(_with("formation.radius", -1))
    proc = subprocess.run(
        [sys.executable, "-m", "swarmctl", "check", str(path)], capture_output=True, text=True, timeout=60
    )
    assert proc.returncode == 2
    assert proc.stderr.strip() == f"swarmctl: error: {path}: formation.radius: must be > 0, got -1"


def test_floats_in_any_notation_are_numbers_in_files_and_on_the_command_line(tmp_path):
    """PyYAML alone reads 1e-1 and 1.0e7 as strings (YAML 1.1): refused as 'not a number' before."""
    text = (MISSIONS / "track.yaml").read_text()
    path = tmp_path / "m.yaml"
    path.write_text(text.replace("kp: 0.9", "kp: 9e-1").replace("duration: 150 ", "duration: 1.5e2"))
    lm = load_mission(path)
    assert lm.mission.controller.kp == 0.9 and lm.mission.duration == 150.0
    assert main(["check", str(path), "--set", "controller.u_max=7E-1", "--set", "sensors.range_noise=1.0e-2"]) == 0
    assert load_mission(path, {"controller": {"kp": 1.2}}).mission.controller.kp == 1.2


def test_a_file_over_1_mb_is_refused_before_it_is_read(tmp_path, capsys):
    path = tmp_path / "huge.yaml"
    path.write_text((MISSIONS / "track.yaml").read_text() + "#" * 1_100_000 + "\n")
    assert main(["check", str(path)]) == 2
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0 and "huge.yaml: larger than 1 MB" in err


def test_a_mesh_open_to_the_network_without_a_signing_key_is_warned_about(capsys):
    assert main(["check", str(MISSIONS / "track.yaml"), "--set", "comms.mesh.host=0.0.0.0"]) == 0
    out = capsys.readouterr().out
    assert "warning: comms.mesh.host: 0.0.0.0 takes the swarm's messages from the network unsigned" in out
    key = "ab" * 32
    assert main(["check", str(MISSIONS / "track.yaml"), "--set", "comms.mesh.host=0.0.0.0",
                 "--set", f"security.signing_key='{key}'"]) == 0
    assert "warning: comms.mesh.host" not in capsys.readouterr().out
    assert not [w for w in load_mission(MISSIONS / "track.yaml").warnings if w[0] == "comms.mesh.host"]
