"""Structured 3-D tables (paper §IV-B): success counts, Table II medians, passage choice, same-passage pairs."""
from __future__ import annotations

from collections import Counter

from hfmpc.common.scene import Scene
from hfmpc.services.experiments.jobs import EpisodeRecord
from hfmpc.services.experiments.stats import paired_differences, quartiles

METRICS = ("path_length_m", "min_clearance_m", "rms_jerk")
METRIC_LABELS = {"path_length_m": "path length [m]", "min_clearance_m": "min. clearance [m]",
                 "rms_jerk": "RMS jerk [m/s³]"}
METHOD_LABELS = {"hf": "HF-MPC", "dijkstra": "Dijkstra-MPC", "ipc": "Adapted IPC"}
# The paper's numbers (section IV-B, Table II), shown beside ours.
PAPER_STARTS = 50
PAPER_TABLE_II = {"hf": {"path_length_m": 13.67, "min_clearance_m": 0.254, "rms_jerk": 1.355},
                  "dijkstra": {"path_length_m": 11.71, "min_clearance_m": 0.056, "rms_jerk": 1.775},
                  "ipc": {"path_length_m": 12.49, "min_clearance_m": 0.248, "rms_jerk": 2.078}}
PAPER_PASSAGES = {"hf_dijkstra_differ": 23, "hf_negative_y": 48, "dijkstra_split": "even (25/25)"}
PAPER_SAME_PASSAGE = {"pairs": 27,
                      "path_length_m": {"median": 1.95, "q1": 1.42, "q3": 2.26},
                      "min_clearance_m": {"median": 0.198, "q1": 0.196, "q3": 0.201},
                      "rms_jerk": {"median": -0.484, "q1": -0.533, "q3": -0.336},
                      "sign": {"path_length_m": "positive", "min_clearance_m": "positive", "rms_jerk": "negative"}}


def method_summary(records: list[EpisodeRecord]) -> dict:
    """Counts of one method's episodes and the quartiles of each metric over its successful ones."""
    reports = [r.report for r in records if r.report is not None]
    good = [r for r in reports if r["success"]]
    return {
        "episodes": len(records),
        "successes": len(good),
        "collisions": sum(bool(r["collision"]) for r in reports),
        "timeouts": sum(bool(r["timeout"]) for r in reports),
        "errors": [{"start_index": rec.job.start_index, "error": rec.error} for rec in records if rec.report is None],
        "outcomes": dict(Counter(r["outcome"] for r in reports)),
        "metrics": {m: quartiles([r[m] for r in good]) for m in METRICS},
        "qp_ms_median_of_episodes": quartiles([r["qp_ms"]["median"] for r in reports]),
        "qp_ms_max": max((r["qp_ms"]["max"] for r in reports), default=None),
        "episode_wall_s": quartiles([rec.wall_s for rec in records]),
    }


def summarise_structured(records: list[EpisodeRecord], scene: Scene) -> dict:
    by_method: dict[str, dict[int, EpisodeRecord]] = {}
    for record in records:
        by_method.setdefault(record.job.method, {})[record.job.start_index] = record
    starts = sorted({r.job.start_index for r in records})
    methods = {m: method_summary(list(recs.values())) for m, recs in by_method.items()}
    table = [{"method": m, "label": METHOD_LABELS[m], "successes": s["successes"], "episodes": s["episodes"],
              **{k: s["metrics"][k]["median"] for k in METRICS}, "paper": PAPER_TABLE_II[m]}
             for m, s in methods.items()]
    result = {"scene": scene.name, "scene_hash": scene.content_hash, "starts": starts, "methods": methods,
              "table_ii": table, "paper": {"starts": PAPER_STARTS, "table_ii": PAPER_TABLE_II,
                                           "passages": PAPER_PASSAGES, "same_passage": PAPER_SAME_PASSAGE}}
    result["passages"] = passage_choice(by_method, starts, [p.name for p in scene.passages])
    if "hf" in by_method and "dijkstra" in by_method:
        result["same_passage"] = same_passage(by_method["hf"], by_method["dijkstra"])
    return result


def _succeeded(record: EpisodeRecord | None) -> bool:
    return record is not None and record.report is not None and bool(record.report["success"])


def passage_choice(by_method: dict[str, dict[int, EpisodeRecord]], starts: list[int], names: list[str]) -> dict:
    """Passage class per start and method; per method how the successful episodes split between the openings;
    the starts where HF-MPC and Dijkstra-MPC (both successful) crossed different openings."""
    per_start = {str(i): {m: (recs[i].report["passage"] if _succeeded(recs.get(i)) else None)
                          for m, recs in by_method.items()} for i in starts}
    split = {m: dict(Counter(row[m] for row in per_start.values() if row.get(m) is not None))
             for m in by_method}
    choice = {"designated": names, "per_start": per_start, "split": split}
    if "hf" in by_method and "dijkstra" in by_method:
        both = [i for i in starts if _succeeded(by_method["hf"].get(i)) and _succeeded(by_method["dijkstra"].get(i))]
        differ = [i for i in both if per_start[str(i)]["hf"] != per_start[str(i)]["dijkstra"]]
        choice.update(compared=len(both), hf_dijkstra_differ=len(differ), differing_starts=differ)
    return choice


def same_passage(hf: dict[int, EpisodeRecord], dijkstra: dict[int, EpisodeRecord]) -> dict:
    """Starts where both succeeded through the same designated opening; paired differences HF − Dijkstra."""
    starts = sorted(i for i in hf if _succeeded(hf[i]) and _succeeded(dijkstra.get(i))
                    and hf[i].report["passage"] not in (None, "none")
                    and hf[i].report["passage"] == dijkstra[i].report["passage"])
    return {"starts": starts, "pairs": len(starts),
            "absolute": {m: {"hf": [hf[i].report[m] for i in starts],
                             "dijkstra": [dijkstra[i].report[m] for i in starts]} for m in METRICS},
            "differences": {m: paired_differences([hf[i].report[m] for i in starts],
                                                  [dijkstra[i].report[m] for i in starts]) for m in METRICS}}
