"""The dashboard's force rows: felt (master) against sensed (follower) per DOF, and the wall's force
on the catheter tip with the model that gave it (telecath/observe/dashboard.py)."""

import msgspec
import pytest
from rich.console import Console

from telecath.core.status import FollowerStatus, MasterStatus, NamedForces, TipStatus, decode_status
from telecath.observe.dashboard import DashboardModel, force_rows, render

FOLLOWER = decode_status(msgspec.json.encode({
    "site": "follower", "session": "lab1", "t": 5.0, "mode": "ENGAGED",
    "force": {"T_n": -1.25, "R_mnm": 0.5, "B_mnm": 0.0},
    "tip": {"position_cm": [0.0, 0.0, 10.0], "source": "rod_model", "fallbacks": 3, "rod_weight": 1.0,
            "rod_substeps": 2, "contact_force_n": [0.3, 0.0, -1.2], "rod_realtime_factor": 0.91},
}))
MASTER = decode_status(msgspec.json.encode({
    "site": "master", "session": "lab1", "t": 5.0, "mode": "ENGAGED", "force": {"T_n": -1.0, "R_mnm": 0.5, "B_mnm": 0.0},
}))
replace = msgspec.structs.replace


def rows(follower=FOLLOWER, master=MASTER) -> dict[str, str]:
    return dict(force_rows(follower, master))


def test_felt_against_sensed_per_dof_with_their_ratio():
    assert isinstance(FOLLOWER, FollowerStatus) and isinstance(MASTER, MasterStatus)
    r = rows()
    assert r["feeder T"] == "sensed -1.250 N  felt -1.000 N  felt/sensed 0.80"
    assert r["handler R"] == "sensed 0.50 mN·m  felt 0.50 mN·m  felt/sensed 1.00"
    assert r["knob B"].endswith("felt/sensed —")  # nothing sensed: no ratio to draw


def test_the_tip_wall_force_and_its_model():
    r = rows()
    assert r["tip wall"].startswith("|F| 1.237 N  felt/|F| 0.81")  # sqrt(0.3² + 1.2²); 1.0 N felt
    assert "(0.30, 0.00, -1.20) N" in r["tip wall"]
    assert r["tip model"] == "rod_model (rod weight 1.00)  fallbacks 3  substeps 2  rod 0.91× real time"
    fallen = replace(FOLLOWER, tip=replace(FOLLOWER.tip, source="tip_map", rod_weight=0.4, rod_error="worker exited (1)",
                                           rod_realtime_factor=None))
    assert rows(fallen)["tip model"] == "tip_map (rod weight 0.40)  fallbacks 3  substeps 2  error: worker exited (1)"


def test_without_a_master_or_a_contact_model_it_says_so():
    r = rows(replace(FOLLOWER, tip=TipStatus(position_cm=(0.0, 0.0, 0.0))), None)
    assert r["feeder T"] == "sensed -1.250 N  felt —  felt/sensed —"
    assert r["tip"] == "no contact model"
    assert rows(master=replace(MASTER, force=None))["feeder T"].endswith("felt —  felt/sensed —")


@pytest.mark.parametrize("width", [60, 120])
def test_the_force_panel_is_drawn_and_fits(width):
    model = DashboardModel("lab1", started_at=0.0)
    model.ingest("master", MASTER, 5.0)
    model.ingest("follower", replace(FOLLOWER, force=NamedForces(T_n=-1.25, R_mnm=0.5, B_mnm=0.0)), 5.0)
    console = Console(width=width, height=80, record=True, color_system=None, legacy_windows=False)
    console.print(render(model.snapshot(5.1), width))
    text = console.export_text()
    if width >= 120:  # narrower, rich shortens the panel's title
        assert "force: felt (master) vs sensed (follower)" in text
    assert "sensed -1.250 N" in text and "rod_model" in text
    assert all(len(line) <= width for line in text.splitlines())
    only_master = DashboardModel("lab1", started_at=0.0)
    only_master.ingest("master", MASTER, 5.0)
    console.print(render(only_master.snapshot(5.0), width))
    assert "felt/sensed" not in console.export_text()  # no follower: no force panel
