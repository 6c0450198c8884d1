"""End to end on a short simulated scan, measured against the simulator's truth."""
import json

import pytest

from scanmap.config import load_config
from scanmap.session import open_session


@pytest.fixture(scope="module")
def sim_scan(tmp_path_factory):
    pytest.importorskip("open3d")
    from devices.simulator.scan import simulate
    out = tmp_path_factory.mktemp("sim") / "scan"
    simulate(out, load_config(None, {"simulator": {"seed": 3, "frames": 16, "faults": "jumps"}}).simulator)
    return out


def test_simulated_scan_meets_the_targets(sim_scan, tmp_path):
    from pipelines.stitching.evaluate import evaluate
    from pipelines.stitching.run import run_stitching, write_outputs
    session = open_session(sim_scan / "session")
    res = run_stitching(session, load_config().stitch)
    js = write_outputs(res, tmp_path / "out")
    fig = evaluate(session, json.loads(js.read_text()), sim_scan / "truth")
    assert fig["pairs_needed"] >= 10
    assert fig["stitched_share"] >= 0.95
    assert fig["wrong_pairs"] == 0
    assert fig["inlier_reproj_median_px"] <= 1.5
    assert fig["rotation_err_median_deg"] <= 1.0
    assert fig["rotation_err_median_deg"] < fig["rotation_err_decomposition_median_deg"]
    assert fig["chosen_is_nearest_share"] >= 0.9
    assert fig["jump_pairs"] >= 3 and fig["jump_pairs_flagged_share"] >= 0.8   # 8 of 9 here
    assert fig["unaffected_flagged_share"] <= 0.1
    assert fig["panoramas"] >= 1 and list((tmp_path / "out" / "panoramas").glob("*.png"))
