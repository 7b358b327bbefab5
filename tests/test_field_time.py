"""`agent field --time` and `agent plot --time` on a recording of a tidal simulation.

Truth: the simulator's own flow (a uniform current plus an M2 tidal ellipse) evaluated at the
simulated time of each requested instant (Unix time minus the simulator's epoch).
"""

from __future__ import annotations

import datetime as dt
import json

import numpy as np
import pytest

from agent.core.config import AgentConfig
from agent.core.estimator_config import EstimatorConfig, PriorConfig
from agent.core.geo import LocalFrame
from agent.tools.fieldmap import FieldTimeError, parse_time, resolve_time, utc_text
from sim.config import make_flow
from tests.support.cli import error_lines, run_cli
from tests.support.harness import THINNED, recorded_run, sim_config

HOUR = 3600.0
SIM = sim_config(flow="uniform", flow_params=dict(east_mps=0.05, north_mps=0.0), tide_mps=0.3,
                 tide_constituents=("M2",), square_m=4000.0, cycles=6, surface_s=300.0)
AGENT = AgentConfig(log_dir=None, learn_every=1, detector=THINNED,
                    estimator=EstimatorConfig(prior=PriorConfig(time_model="se", constituents=("M2",))))
GRID = (-0.03, 0.03, -0.03, 0.03, 5, 6)   # degrees about the simulator's origin, counts


@pytest.fixture(scope="module")
def tidal(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("tidal")
    h = recorded_run(SIM, AGENT, tmp / "run.mcap")
    assert len(h.agent.cycles) >= 5, "the tidal simulation completed too few cycles"
    lat0, lon0 = SIM.origin_lat_deg, SIM.origin_lon_deg
    spec = (lat0 + GRID[0], lat0 + GRID[1], lon0 + GRID[2], lon0 + GRID[3], GRID[4], GRID[5])
    return {"tmp": tmp, "mcap": tmp / "run.mcap", "grid": ",".join(f"{v:.6f}" for v in spec[:4]) + f",{spec[4]},{spec[5]}",
            "last": h.agent.cycles[-1]}


def _field(tidal, name: str, *time_args) -> dict:
    out = tidal["tmp"] / f"{name}.json"
    p = run_cli("field", tidal["mcap"], "--grid", tidal["grid"], "--json", out, *time_args)
    assert p.returncode == 0, p.stderr[-3000:]
    return json.loads(out.read_text())


def _mean(doc) -> np.ndarray:
    return np.array([[p["east_mps"], p["north_mps"]] for p in doc["points"]])


def _truth(doc) -> np.ndarray:
    frame = LocalFrame(SIM.origin_lat_deg, SIM.origin_lon_deg)
    en = frame.to_en_m(np.array([p["lat"] for p in doc["points"]]), np.array([p["lon"] for p in doc["points"]]))
    unix = dt.datetime.fromisoformat(doc["time_utc"]).timestamp()
    return make_flow(SIM).velocity(en, unix - SIM.epoch_unix_s)


@pytest.fixture(scope="module")
def fields(tidal):
    iso = dt.datetime.fromtimestamp(tidal["last"]["surface_unix_s"] - 3 * HOUR, tz=dt.timezone.utc)
    return {"default": _field(tidal, "default"), "zero": _field(tidal, "zero", "--time", "+0h"),
            "back": _field(tidal, "back", "--time", "-3h"),
            "iso": _field(tidal, "iso", "--time", iso.isoformat().replace("+00:00", "Z"))}


def test_field_at_two_times_changes_as_the_tide_does(fields):
    now, back = fields["default"], fields["back"]
    assert back["time_s"] == pytest.approx(now["time_s"] - 3 * HOUR, abs=1e-6)
    true_change = _truth(now) - _truth(back)
    est_change = _mean(now) - _mean(back)
    rms_true = float(np.sqrt(np.mean(np.sum(true_change**2, 1))))
    assert rms_true > 0.15        # half an M2 quarter-period: the tide turned a lot (a static field: no change)
    rms_err = float(np.sqrt(np.mean(np.sum((est_change - true_change) ** 2, 1))))
    assert rms_err < 0.2 * rms_true
    for doc in (now, back):       # and each field matches the truth at its own time
        assert np.sqrt(np.mean(np.sum((_mean(doc) - _truth(doc)) ** 2, 1))) < 0.05


def test_plus_zero_is_the_default_and_an_iso_time_is_the_same_instant(fields, tidal):
    assert fields["zero"] == fields["default"]
    stamp = dt.datetime.fromisoformat(fields["default"]["time_utc"]).timestamp()   # to the second
    assert 0.0 <= tidal["last"]["surface_unix_s"] - stamp < 1.0
    np.testing.assert_allclose(_mean(fields["iso"]), _mean(fields["back"]), rtol=0, atol=1e-9)
    assert fields["iso"]["time_s"] == pytest.approx(fields["back"]["time_s"], abs=1e-4)


@pytest.mark.parametrize("value", ["+3x", "tomorrow", "3h", "2026-12-16T12:00:00", "+400d", "+h", "2026-13-01T00:00Z"])
def test_bad_time_values_are_refused_with_one_line(value):
    """The parser refuses each with one line naming it; `field` and `plot` both give that line
    after "--time" (the next test, once per command: they parse --time before anything runs)."""
    with pytest.raises(FieldTimeError) as refused:
        parse_time(value)
    assert repr(value) in str(refused.value) and "\n" not in str(refused.value)


@pytest.mark.parametrize("command", ["field", "plot"])
def test_a_bad_time_on_the_command_line_is_one_line_naming_time(tidal, command):
    out = ["--grid", tidal["grid"], "--json", tidal["tmp"] / "bad.json"] if command == "field" else \
        ["--png", tidal["tmp"] / "bad.png"]
    p = run_cli(command, tidal["mcap"], *out, "--time", "+3x")
    lines = error_lines(p)
    assert p.returncode == 2 and len(lines) == 1 and "--time '+3x'" in lines[0] and "Traceback" not in p.stderr, \
        p.stderr


def test_a_time_far_from_the_data_is_refused_after_the_replay(tidal):
    p = run_cli("field", tidal["mcap"], "--grid", tidal["grid"], "--json", tidal["tmp"] / "far.json",
                "--time", "2031-06-01T00:00:00Z")
    lines = error_lines(p)
    assert p.returncode == 2 and len(lines) == 1 and "--time" in lines[0] and "latest surfacing" in lines[0]


def test_plot_at_a_time_names_it(tidal, monkeypatch):
    """The CLI draws it; in-process, the drawn arrows are the field at that time (as `agent field`
    gives it) and the title names that instant."""
    pytest.importorskip("matplotlib", reason="the plot needs the plot extra")
    from matplotlib.figure import Figure

    from agent.tools.fieldmap import plot_log

    png = tidal["tmp"] / "at.png"
    p = run_cli("plot", tidal["mcap"], "--png", png, "--time", "-90m")
    assert p.returncode == 0, p.stderr[-3000:]
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    drawn = {}

    def keep(fig, *args, **kwargs):
        ax = fig.axes[0]
        quiver = next(c for c in ax.collections if hasattr(c, "U"))
        drawn[len(drawn)] = (ax.get_title(loc="left"), np.column_stack([quiver.U.ravel(), quiver.V.ravel()]))

    monkeypatch.setattr(Figure, "savefig", keep)
    plot_log(tidal["mcap"], png)
    plot_log(tidal["mcap"], png, when=parse_time("-90m"))
    (title_now, now), (title_back, back) = drawn[0], drawn[1]
    last_unix = tidal["last"]["surface_unix_s"]
    assert utc_text(last_unix) in title_now and "+0.0 h" in title_now
    assert utc_text(last_unix - 5400.0) in title_back and "-1.5 h" in title_back
    assert np.sqrt(np.mean(np.sum((now - back) ** 2, 1))) > 0.05     # the tide turned in 90 minutes


def test_time_parsing_against_hand_computed_instants():
    latest = 5000.0
    for text, expected in (("+3h", latest + 3 * HOUR), ("-30m", latest - 1800.0), ("+2d", latest + 172800.0),
                           ("+90s", latest + 90.0), ("+0.5h", latest + 1800.0), ("-0h", latest)):
        assert resolve_time(parse_time(text), latest, None) == pytest.approx(expected, abs=1e-9)
    offset = 1.8e9
    iso = parse_time("2027-01-15T10:00:00+02:00")   # = 08:00 UTC
    unix = dt.datetime(2027, 1, 15, 8, tzinfo=dt.timezone.utc).timestamp()
    assert resolve_time(iso, unix - offset - 100.0, offset) == pytest.approx(unix - offset, abs=1e-6)
    assert resolve_time(parse_time("now"), 0.0, offset, now_unix_s=offset + 42.0) == pytest.approx(42.0)
    assert resolve_time(None, latest, offset) == latest
    with pytest.raises(FieldTimeError, match="no Unix"):
        resolve_time(parse_time("now"), latest, None, now_unix_s=offset)
