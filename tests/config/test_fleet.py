"""Per-vehicle settings: a ``vehicles.fleet`` entry wins over the mission, which wins over the profile."""

import yaml

from swarmctl.cli import main
from swarmctl.config import load_mission
from swarmctl.rundir.writer import resolved_mission, write_mission
from tests.conftest import MISSIONS


def _mission(tmp_path, **vehicles):
    doc = yaml.safe_load((MISSIONS / "track.yaml").read_text())
    doc["vehicles"].update(vehicles)
    path = tmp_path / "fleet.yaml"
    path.write_text(yaml.safe_dump(doc))
    return path


def test_entry_over_mission_over_profile(tmp_path):
    path = _mission(tmp_path, altitude=12.0, link="mavsdk", fleet=[
        {"id": 2, "profile": "px4_x500", "altitude": 9.0, "link": "pymavlink", "mesh": "10.0.0.2:5000"},
        {"id": 3, "profile": "px4_x500"},
    ])
    lm = load_mission(path)
    one, two, three, four = lm.fleet
    assert (one.profile.name, one.altitude_m, one.link) == ("generic_quad", 12.0, "mavsdk")
    assert one.mesh == ("127.0.0.1", 47600)
    assert (two.profile.name, two.altitude_m, two.link, two.mesh) == ("px4_x500", 9.0, "pymavlink", ("10.0.0.2", 5000))
    # The mission's altitude beats the entry's profile default (15 m for the X500).
    assert (three.profile.name, three.altitude_m, three.link) == ("px4_x500", 12.0, "mavsdk")
    assert four.mesh == ("127.0.0.1", 47603) and four.url is None
    # Every consumer reads the effective altitudes through the mission.
    assert lm.mission.altitudes(lm.profile.altitude).tolist() == [12.0, 9.0, 12.0, 12.0]
    assert lm.profile.name == "generic_quad"  # the controller's limits stay the mission profile's


def test_profile_altitude_when_the_mission_has_none(tmp_path):
    lm = load_mission(_mission(tmp_path, altitude=None, fleet=[{"id": 4, "profile": "crazyflie"}]))
    assert [v.altitude_m for v in lm.fleet] == [15.0, 15.0, 15.0, 1.0]
    assert lm.mission.altitudes(lm.profile.altitude).tolist() == [15.0, 15.0, 15.0, 1.0]
    key, message = lm.warnings[-1]
    assert key == "vehicles.fleet[0].profile" and "ask vehicle 4 for more" in message


def test_urls_base_port_and_the_older_name(tmp_path):
    urls = [{"id": i, "url": f"udpin:127.0.0.1:{20000 + i}", "sysid": 10 + i} for i in range(1, 5)]
    lm = load_mission(_mission(tmp_path, links=urls))  # ``links``: the list's older name
    assert lm.mission.vehicles.external
    assert [(v.url, v.sysid) for v in lm.fleet][1] == ("udpin:127.0.0.1:20002", 12)
    lm = load_mission(_mission(tmp_path, base_port=14540))
    assert [v.url for v in lm.fleet] == [f"udpin:127.0.0.1:{14540 + i}" for i in range(4)]
    assert [v.sysid for v in lm.fleet] == [1, 2, 3, 4]
    assert not load_mission(MISSIONS / "track.yaml").mission.vehicles.external


def test_check_prints_every_vehicle(tmp_path, capsys):
    path = _mission(tmp_path, fleet=[{"id": 2, "profile": "crazyflie", "altitude": 2.0}])
    assert main(["check", str(path)]) == 0
    out = capsys.readouterr().out
    rows = [line for line in out.splitlines() if line.startswith("    ") and ": " in line and "mesh" in line]
    assert len(rows) == 4
    assert "2: crazyflie (crazyflie, velocity setpoints, 1 m/s, 2 m/s^2)" in rows[1] and "altitude 2 m" in rows[1]
    assert "1: generic_quad" in rows[0] and "altitude 15 m" in rows[0] and "mesh 127.0.0.1:47600" in rows[0]


def test_a_run_directory_keeps_the_fleet_profiles(tmp_path):
    lm = load_mission(_mission(tmp_path, fleet=[{"id": 2, "profile": "crazyflie"}]))
    run = tmp_path / "run"
    run.mkdir()
    write_mission(run, resolved_mission(lm, {}))
    again = load_mission(run / "mission.yaml")
    assert [v.profile.name for v in again.fleet] == [v.profile.name for v in lm.fleet]
    assert (run / "vehicles" / "crazyflie.yaml").is_file()
    before = lm.mission.altitudes(lm.profile.altitude)
    assert again.mission.altitudes(again.profile.altitude).tolist() == before.tolist()


def test_urls_follow_each_vehicle_s_link(tmp_path, capsys):
    radios = [{"id": i, "url": f"radio://0/80/2M/E7E7E7E7E{i}"} for i in range(1, 5)]
    lm = load_mission(_mission(tmp_path, profile="crazyflie", fleet=radios))  # cflib URIs for Crazyflies
    assert lm.fleet[3].url == "radio://0/80/2M/E7E7E7E7E4"
    mixed = [*radios[:3], {"id": 4, "url": "radio://0/80/2M/E7E7E7E7E4", "profile": "px4_x500"}]
    assert main(["check", str(_mission(tmp_path, profile="crazyflie", fleet=mixed))]) == 2
    err = capsys.readouterr().err
    assert "vehicles.fleet[3].url: unknown link URL 'radio://0/80/2M/E7E7E7E7E4'" in err  # a PX4 needs MAVLink
