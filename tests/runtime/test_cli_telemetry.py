"""`vlaconf-deploy --telemetry`: flags, and an assisted sim episode watched by a real station."""

from __future__ import annotations

import threading

import pytest
import zenoh

from vlaconf.runtime.cli import main
from vlaconf.runtime.fleet import station_config, to_zenoh
from vlaconf.runtime.station import StationClient
from vlaconf.tests.runtime.zenoh_net import free_port, wait_for


def test_flag_combinations_are_checked_before_anything_starts() -> None:
    assert main(["--task", "cup_on_table", "--assist", "--trigger-script", "4-5",
                 "--leader", "remote"]) == 2  # a remote leader needs --telemetry
    assert main(["--task", "cup_on_table", "--telemetry", "--control-cert", "station-a"]) == 2
    assert main(["--task", "cup_on_table", "--telemetry", "--zenoh-tls", "/nope/ca.pem",
                 "/nope/c.pem", "/nope/k.pem"]) == 2


@pytest.mark.slow
def test_station_sees_an_assisted_episode() -> None:
    port = free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    rc: list[int] = []
    argv = ["--task", "cup_on_table", "--episodes", "1", "--assist", "--trigger-script", "30-34",
            "--telemetry", "--robot-name", "cell1", "--zenoh-listen", endpoint]
    robot = threading.Thread(target=lambda: rc.append(main(argv)), daemon=True)
    robot.start()
    sessions: list[zenoh.Session] = []

    def connected() -> bool:  # a client connects once the robot listens
        try:
            sessions.append(zenoh.open(to_zenoh(station_config(connect=[endpoint]))))
        except zenoh.ZError:
            return False
        return True

    wait_for(connected, timeout_s=60, what="the robot's zenoh endpoint")
    with sessions[0] as session:
        station = StationClient(session, "desk")
        wait_for(lambda: (v := station.view("cell1")) is not None and v.state is not None,
                 timeout_s=60, what="state from the robot")
        wait_for(lambda: (v := station.view("cell1")) is not None and v.alert is not None,
                 timeout_s=60, what="the scheduled alert")
        robot.join(timeout=240)
        view = station.view("cell1")
        assert view is not None and view.episode is not None and view.episode.kind == "end"
        assert len(view.confidence) > 0  # the scheduled readings, tagged with their source
    assert rc == [0]
