"""`hfmpc bench` end to end on a reduced set (structured starts 0,1 × every method, maze start 0, one real
distributed flight), through the subcommand's own parser: every artefact exists and parses, the tables agree with
the stored episodes, a rerun reuses everything, and `--flight-logs` reads the flight back. The end-to-end run takes
about 90 s of the two cores: it is in the slow tier (`-m slow`), beside the benchmarks; the parts it assembles are
tested on their own (test_experiments_jobs, _lists, _stats, _tables), and its arguments here."""
from __future__ import annotations

import argparse
import json
from pathlib import Path

import matplotlib.image
import numpy as np
import pytest

from hfmpc.common.errors import InputError
from hfmpc.services.experiments.cli import add_arguments, run
from hfmpc.services.experiments.bench import BenchOptions
from hfmpc.services.experiments.jobs import episode_paths

RESULT_KEYS = {"schema", "command", "created_utc", "wall_s", "machine", "versions", "options", "notes", "errors",
               "figures", "suite_wall_s", "structured", "maze", "flight"}
REPORT_SECTIONS = ["# hfmpc bench all", "## Structured 3-D", "### Success and median metrics", "### Passage choice",
                   "### Same-passage pairs", "## Maze", "## Flight", "## Comparison with the paper", "## Figures",
                   "## Errors"]
ALWAYS_DRAWN = ("c_all_hf", "d_all_dijkstra", "maze", "flight")


def bench(*argv: str) -> int:
    parser = argparse.ArgumentParser()
    add_arguments(parser)
    return run(parser.parse_args(list(argv)))


@pytest.fixture(scope="module")
def out(tmp_path_factory) -> Path:
    folder = tmp_path_factory.mktemp("bench")
    bench("all", "--out", str(folder), "--starts", "0,1", "--maze-starts", "0", "--flights", "1", "--workers", "2")
    return folder


@pytest.fixture(scope="module")
def results(out) -> dict:
    return json.loads((out / "results.json").read_text())


@pytest.mark.slow
@pytest.mark.process
def test_results_json_has_every_table(results):
    assert RESULT_KEYS <= set(results), sorted(RESULT_KEYS - set(results))
    methods = results["options"]["methods_run"]
    assert set(methods) == {"hf", "dijkstra", "ipc"}
    s = results["structured"]
    assert s["starts"] == [0, 1] and [r["method"] for r in s["table_ii"]] == methods
    assert set(s["passages"]["per_start"]) == {"0", "1"}
    assert s["same_passage"]["pairs"] == len(s["same_passage"]["starts"])
    assert results["maze"]["starts"] == [0] and results["maze"]["rows"][0]["route_horizons"] > 40
    assert results["flight"]["runs"] == 1 and results["wall_s"] > 0
    # HF-MPC is required to run everywhere; the other methods' failures are reported (report.md "Errors").
    assert not [e for e in results["errors"] if e["method"] == "hf"], results["errors"]
    assert all(e["error"] for e in results["errors"])


@pytest.mark.slow
@pytest.mark.process
def test_tables_agree_with_the_stored_episodes(out, results):
    s = results["structured"]
    for method in results["options"]["methods_run"]:
        reports = [json.loads(episode_paths(out, "structured", method, i)[0].read_text()) for i in (0, 1)]
        assert all(episode_paths(out, "structured", method, i)[1].is_file() for i in (0, 1))
        good = [r["path_length_m"] for r in reports if r["success"]]
        row = next(r for r in s["table_ii"] if r["method"] == method)
        assert row["successes"] == len(good)
        assert row["path_length_m"] == (pytest.approx(float(np.median(good))) if good else None)
        assert [r["passage"] if r["success"] else None for r in reports] == \
            [s["passages"]["per_start"][str(i)][method] for i in (0, 1)]


@pytest.mark.slow
@pytest.mark.process
def test_report_has_every_section_and_figures_are_pngs(out, results):
    report = (out / "report.md").read_text()
    positions = [report.find(heading) for heading in REPORT_SECTIONS]
    assert -1 not in positions and positions == sorted(positions), dict(zip(REPORT_SECTIONS, positions))
    hf = next(r for r in results["structured"]["table_ii"] if r["method"] == "hf")
    assert f"| HF-MPC | {hf['successes']}/2 (50/50) | {hf['path_length_m']:.3f} (13.670) |" in report
    figures = results["figures"]
    assert set(ALWAYS_DRAWN) <= set(figures)
    for name, where in figures.items():
        if where.startswith("skipped"):
            assert name not in ALWAYS_DRAWN, where
            continue
        image = matplotlib.image.imread(where)
        assert image.ndim == 3 and min(image.shape[:2]) > 200 and image.std() > 0.01, name
        assert f"]({Path(where).relative_to(out)})" in report


@pytest.mark.slow
@pytest.mark.process
def test_rerun_reuses_everything_and_flight_logs_read_back(out, results, tmp_path):
    assert bench("all", "--out", str(out), "--starts", "0,1", "--maze-starts", "0", "--flights", "1") in (0, 1)
    again = json.loads((out / "results.json").read_text())
    # Only episodes that raised (nothing stored) are run again.
    for suite in ("structured", "maze"):
        assert again[suite]["episodes_run"] == sum(e["suite"] == suite for e in results["errors"])
    assert again["flight"]["rows"][0]["reused"] is True
    assert again["structured"]["table_ii"] == results["structured"]["table_ii"]
    bench("flight", "--out", str(tmp_path), "--flight-logs", str(out / "flights" / "0"))
    read_back = json.loads((tmp_path / "results.json").read_text())["flight"]["rows"][0]
    first = results["flight"]["rows"][0]
    assert {k: read_back[k] for k in ("qp_ms", "tracking_rms_m", "min_planned_clearance_m", "success")} == \
        {k: first[k] for k in ("qp_ms", "tracking_rms_m", "min_planned_clearance_m", "success")}
    assert (tmp_path / "figures" / "flight.png").is_file()


@pytest.mark.parametrize("argv, field", [
    (["structured", "--methods", "hf,rrt"], "--methods"),
    (["structured", "--starts", "0-99"], "--starts"),
    (["maze", "--maze-starts", "x"], "--maze-starts"),
    (["structured", "--workers", "0"], "--workers"),
    (["flight", "--flights", "-1"], "--flights"),
])
def test_bad_arguments_name_the_flag(argv, field, tmp_path):
    with pytest.raises(InputError) as err:
        bench(*argv, "--out", str(tmp_path))
    assert err.value.field == field
    assert not (tmp_path / "results.json").exists()


def test_flight_logs_without_a_log_are_refused(tmp_path):
    with pytest.raises(InputError) as err:
        bench("flight", "--out", str(tmp_path / "out"), "--flight-logs", str(tmp_path))
    assert err.value.field == "--flight-logs" and "flight.mcap" in err.value.reason


@pytest.mark.parametrize("change, field", [({"command": "everything"}, "command"), ({"workers": 0}, "workers"),
                                           ({"flights": -2}, "flights"), ({"methods": ("hf", "rrt")}, "methods"),
                                           ({"methods": ()}, "methods")])
def test_bench_options_are_validated(change, field, tmp_path):
    with pytest.raises(InputError) as err:
        BenchOptions(**{"command": "structured", "out_dir": tmp_path, **change})
    assert err.value.field == field
