"""issue 18 item 3: the default compass/DVL gate is safe on a real vehicle's log, and a sensor
whose noise settings are wrong is reported instead of silently gated."""

import json
import math
from pathlib import Path

import jax
import pytest

from jaxslam import cli, logs, pipeline, sim

ROOT = Path(__file__).resolve().parents[1]
STPERE = ROOT.parent / "shared" / "data" / "stpere_marina"


def wilson_hilferty(p: float, dof: float) -> float:
    """Chi-square quantile (Wilson and Hilferty 1931), independent of the library's."""
    z = {0.025: -1.959963984540054, 0.975: 1.959963984540054}[p]
    a = 2.0 / (9.0 * dof)
    return dof * (1.0 - a + z * math.sqrt(a)) ** 3


def test_a_dvl_noisier_than_its_setting_is_reported_not_gated(tmp_path, capsys):
    """The simulated DVL is 5x noisier than the filter's default sigma (as on real vehicles
    whose sigmas are guessed): with the defaults no reading is thrown away, the report gives
    the DVL's NIS per dof (about 25, against 95 % bounds near 1) and a warning names it."""
    cfg = sim.SimConfig(sigma_dvl=0.1, max_duration=150.0)
    m = sim.simulate_jit(jax.random.key(3), "one_loop", cfg)
    logs.write_log(tmp_path / "log", pipeline.mission_to_log(m, "noisy_dvl", 3, cfg))
    (tmp_path / "c.json").write_text(json.dumps({"filter": {"n_max": 32}}))
    args = ["run", str(tmp_path / "log"), "--out", str(tmp_path / "out")]
    assert cli.main([*args, "--config", str(tmp_path / "c.json")]) == 0
    (report,) = [json.loads(p.read_text()) for p in (tmp_path / "out").glob("*/report.json")]
    assert report["counts"]["nav_rejected"] == 0
    dvl = report["consistency"]["dvl"]
    assert 15 < dvl["nis_per_dof"] < 40  # (0.1 / 0.02)^2 = 25, less the state's share
    lo, hi = dvl["bounds_95"]
    assert lo == pytest.approx(wilson_hilferty(0.025, dvl["dof"]) / dvl["dof"], rel=1e-3)
    assert hi == pytest.approx(wilson_hilferty(0.975, dvl["dof"]) / dvl["dof"], rel=1e-3)
    compass = report["consistency"]["compass"]  # simulated as the settings say
    assert 0.5 < compass["nis_per_dof"] < 2.0
    text = capsys.readouterr()
    said = text.out + text.err
    assert "dvl: innovations" in said and "larger" in said
    assert "compass: innovations" not in said


@pytest.mark.skipif(not STPERE.is_dir(), reason="shared St Pere data absent")
def test_the_default_gate_keeps_every_reading_of_the_st_pere_log(tmp_path):
    """With experiments/configs/stpere.json and the defaults, no compass or DVL reading of the
    real AUV log is rejected (the gate at 1 - 1e-6 rejected 1,193 good DVL readings)."""
    assert cli.main(["convert", "stpere", str(STPERE), "--out", str(tmp_path / "log")]) == 0
    config = ROOT / "experiments" / "configs" / "stpere.json"
    args = ["run", str(tmp_path / "log"), "--out", str(tmp_path / "out"), "--config", str(config)]
    assert cli.main(args) == 0
    (report,) = [json.loads(p.read_text()) for p in (tmp_path / "out").glob("*/report.json")]
    assert report["counts"]["nav_rejected"] == 0
    assert report["consistency"]["dvl"]["nis_per_dof"] > 2  # the nominal DVL sigma is too small
