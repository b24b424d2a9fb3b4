"""The Structured 3-D and flight tables from hand-made episode records (pure bookkeeping, hand-computed answers),
and the report's verdicts computed from them."""
from __future__ import annotations

from pathlib import Path

import pytest

from hfmpc.common.scene import load_scene
from hfmpc.services.experiments.jobs import EpisodeRecord, Job
from hfmpc.services.experiments.report import structured_comparison, structured_section
from hfmpc.services.experiments.structured import summarise_structured

ROOT = Path(__file__).resolve().parents[1]
SCENE = load_scene(ROOT / "scenes" / "structured3d.toml")


def record(method: str, i: int, passage: str | None, path: float = 12.0, clearance: float = 0.1,
           jerk: float = 1.5, success: bool = True) -> EpisodeRecord:
    job = Job("structured", str(SCENE.source), method, i, None, "{}")
    if passage is None:
        return EpisodeRecord(job, None, 1.0, reused=False, error="InputError: boom")
    report = {"success": success, "collision": False, "timeout": not success,
              "outcome": "success" if success else "timeout", "passage": passage, "path_length_m": path,
              "min_clearance_m": clearance, "rms_jerk": jerk, "qp_ms": {"median": 0.5, "p95": 0.9, "max": 2.0}}
    return EpisodeRecord(job, report, 1.0, reused=False)


@pytest.fixture()
def summary() -> dict:
    neg, pos = "gate-neg-y", "gate-pos-y"
    records = [
        record("hf", 0, neg, 13.0, 0.30, 1.2), record("dijkstra", 0, neg, 12.0, 0.10, 1.6),
        record("hf", 1, neg, 14.0, 0.25, 1.3), record("dijkstra", 1, pos, 11.0, 0.05, 1.9),
        record("hf", 2, pos, 12.5, 0.28, 1.1), record("dijkstra", 2, pos, 12.0, 0.08, 1.0),
        record("hf", 3, neg, 13.5, 0.31, 1.25), record("dijkstra", 3, neg, 99.0, 0.0, 9.0, success=False),
        record("hf", 4, None), record("dijkstra", 4, neg, 11.5, 0.06, 1.7),
    ]
    return summarise_structured(records, SCENE)


def test_counts_and_medians_over_successes(summary):
    hf, dij = summary["methods"]["hf"], summary["methods"]["dijkstra"]
    assert (hf["episodes"], hf["successes"], len(hf["errors"])) == (5, 4, 1)
    assert (dij["episodes"], dij["successes"], dij["timeouts"]) == (5, 4, 1)
    assert hf["metrics"]["path_length_m"]["median"] == pytest.approx(13.25)      # of 12.5, 13, 13.5, 14
    assert dij["metrics"]["min_clearance_m"]["median"] == pytest.approx(0.07)    # of 0.05, 0.06, 0.08, 0.10
    row = {r["method"]: r for r in summary["table_ii"]}
    assert row["dijkstra"]["rms_jerk"] == pytest.approx(1.65) and row["hf"]["paper"]["path_length_m"] == 13.67


def test_passage_choice(summary):
    p = summary["passages"]
    assert p["split"] == {"hf": {"gate-neg-y": 3, "gate-pos-y": 1}, "dijkstra": {"gate-neg-y": 2, "gate-pos-y": 2}}
    # Starts 0-2 have both successful; start 1 differs.
    assert (p["compared"], p["hf_dijkstra_differ"], p["differing_starts"]) == (3, 1, [1])
    assert p["per_start"]["3"] == {"hf": "gate-neg-y", "dijkstra": None}


def test_same_passage_pairs(summary):
    same = summary["same_passage"]
    assert same["starts"] == [0, 2]
    d = same["differences"]
    assert d["path_length_m"]["differences"] == pytest.approx([1.0, 0.5])
    assert d["path_length_m"]["median"] == pytest.approx(0.75)
    assert d["min_clearance_m"]["fraction"]["positive"] == 1.0
    assert d["rms_jerk"]["differences"] == pytest.approx([-0.4, 0.1])
    assert d["rms_jerk"]["fraction"] == {"positive": 0.5, "negative": 0.5, "zero": 0.0}


def test_report_verdicts_follow_the_numbers(summary):
    lines = structured_comparison(summary)
    text = "\n".join(lines)
    # HF longer, more clearance, less jerk (medians 1.225 vs 1.65): the paper's three HF/Dijkstra orderings hold.
    assert text.count("Dijkstra-MPC (") == 3 and text.count(" — holds.") == 3
    assert "here 13.250 vs 11.750 — holds" in text
    assert "reduced run (5 of the 50 starts)" in text
    assert "Δ is negative for 50% of 2 pairs — does not hold" in text
    assert "Δ is positive for 100% of 2 pairs — holds for every pair" in text
    assert "HF-MPC 4/5" in text and "not all" in text
    section = "\n".join(structured_section(summary))
    assert "| HF-MPC | 4/5 (50/50) | 13.250 (13.670) |" in section
    assert "from 1 of 3 starts" in section


def test_structured_figures_draw_the_different_and_same_passage_cases(summary, tmp_path):
    import matplotlib.image
    import numpy as np

    from hfmpc.common.trajectory import Segments
    from hfmpc.services.experiments.figures import structured_figures
    from hfmpc.services.experiments.jobs import episode_paths

    for method in ("hf", "dijkstra"):
        for i in range(5):
            # Straight constant-velocity flights from the start (zero jerk), enough for the plots.
            x0 = np.concatenate([SCENE.starts[i], [1.0, 0.0, 0.0], np.zeros(3)])
            traj = Segments.from_plan(x0, 0.0, 0.1, np.zeros((50, 3)))
            _, npz_path = episode_paths(tmp_path, "structured", method, i)
            npz_path.parent.mkdir(parents=True, exist_ok=True)
            np.savez(npz_path, **traj.to_npz_arrays())
    made = structured_figures(tmp_path, SCENE, summary)
    assert set(made) == {"a_different_passage", "b_same_passage", "same_passage_boxplots", "c_all_hf",
                         "d_all_dijkstra"}
    for name, where in made.items():
        assert matplotlib.image.imread(where).shape[2] in (3, 4), name
    assert made["a_different_passage"].endswith("a_different_passage.png")


def test_an_ipc_only_rank_change_is_explained_as_a_system_comparison():
    records = [record("hf", 0, "gate-neg-y", 13.0, 0.30, 1.2), record("dijkstra", 0, "gate-neg-y", 12.0, 0.10, 1.6),
               record("ipc", 0, "gate-neg-y", 12.5, 0.20, 0.8)]
    lines = structured_comparison(summarise_structured(records, SCENE))
    jerk = [line for line in lines if line.startswith("- All three") and "RMS jerk" in line]
    assert len(jerk) == 1 and "does not hold only in Adapted IPC's place" in jerk[0]
    # Path (Dijkstra, IPC, HF) and clearance (HF, IPC, Dijkstra) keep the paper's order.
    assert sum("All three" in line and "— the ordering holds." in line for line in lines) == 2
