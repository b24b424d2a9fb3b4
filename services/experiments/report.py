"""report.md from results.json: the tables, the comparison with the paper's numbers (every number and verdict
computed from the results), the figures and any errors."""
from __future__ import annotations

import math
import os
from pathlib import Path

from hfmpc.services.experiments.structured import METHOD_LABELS, METRIC_LABELS, METRICS

# The sense of "better" per metric, for ranking methods by their medians.
LOWER_IS_BETTER = {"path_length_m": True, "min_clearance_m": False, "rms_jerk": True}


def _num(value, digits: int = 3) -> str:
    if value is None or (isinstance(value, float) and not math.isfinite(value)):
        return "–"
    return f"{value:.{digits}f}"


def _table(header: list[str], rows: list[list[str]]) -> list[str]:
    return ["| " + " | ".join(header) + " |", "|" + "|".join("---" for _ in header) + "|",
            *("| " + " | ".join(row) + " |" for row in rows), ""]


def _ranking(values: dict[str, float | None], metric: str) -> list[str]:
    known = {m: v for m, v in values.items() if v is not None}
    return sorted(known, key=lambda m: known[m] if LOWER_IS_BETTER[metric] else -known[m])


# --------------------------------------------------------------------------------------------------- structured

def structured_section(s: dict) -> list[str]:
    out = [f"## Structured 3-D ({s['scene']}, {len(s['starts'])} starts)", "",
           "### Success and median metrics (Table II layout; the paper's value in parentheses)", ""]
    rows = []
    for row in s["table_ii"]:
        paper = row["paper"]
        rows.append([row["label"], f"{row['successes']}/{row['episodes']} ({s['paper']['starts']}/"
                                   f"{s['paper']['starts']})",
                     *(f"{_num(row[m])} ({_num(paper[m])})" for m in METRICS)])
    out += _table(["method", "success", *(METRIC_LABELS[m] for m in METRICS)], rows)
    out.append("Medians over the successful episodes. Outcomes: " + "; ".join(
        f"{METHOD_LABELS[m]} {v['outcomes']}" for m, v in s["methods"].items()) + ".")
    out.append("")
    p = s["passages"]
    out += ["### Passage choice", ""]
    for m, split in p["split"].items():
        out.append(f"- {METHOD_LABELS[m]}: " + (", ".join(f"{name} {n}" for name, n in sorted(split.items()))
                                                or "no successful episode"))
    if "hf_dijkstra_differ" in p:
        out.append(f"- HF-MPC and Dijkstra-MPC crossed different openings from {p['hf_dijkstra_differ']} of "
                   f"{p['compared']} starts where both succeeded (paper: {s['paper']['passages']['hf_dijkstra_differ']}"
                   f" of {s['paper']['starts']}); starts: {p['differing_starts']}.")
    out.append("")
    methods = list(p["split"])
    out += _table(["start", *(METHOD_LABELS[m] for m in methods)],
                  [[i, *(str(row.get(m) or "–") for m in methods)] for i, row in p["per_start"].items()])
    same = s.get("same_passage")
    if same is not None:
        paper = s["paper"]["same_passage"]
        out += [f"### Same-passage pairs ({same['pairs']} starts; paper: {paper['pairs']})", "",
                "Paired differences Δ = HF-MPC − Dijkstra-MPC over the starts where both crossed the same opening.",
                ""]
        rows = []
        for m in METRICS:
            d = same["differences"][m]
            f = d["fraction"]
            pm = paper[m]
            rows.append([METRIC_LABELS[m], f"{_num(d['median'])} [{_num(d['q1'])}, {_num(d['q3'])}]",
                         f"{_num(f['positive'], 2)} / {_num(f['negative'], 2)} / {_num(f['zero'], 2)}",
                         f"{pm['median']:+.3f} [{pm['q1']:+.3f}, {pm['q3']:+.3f}]"])
        out += _table(["metric", "Δ median [Q1, Q3]", "fraction Δ > 0 / < 0 / = 0", "paper Δ median [Q1, Q3]"],
                      rows)
    return out


def structured_comparison(s: dict) -> list[str]:
    out = []
    n, paper_n = len(s["starts"]), s["paper"]["starts"]
    if n < paper_n:
        out.append(f"- This is a reduced run ({n} of the {paper_n} starts): orderings over so few starts are not "
                   f"conclusive.")
    medians = {row["method"]: {m: row[m] for m in METRICS} for row in s["table_ii"]}
    paper_medians = s["paper"]["table_ii"]
    if "hf" in medians and "dijkstra" in medians:
        for m in METRICS:
            hf, dij = medians["hf"][m], medians["dijkstra"][m]
            paper_sign = paper_medians["hf"][m] > paper_medians["dijkstra"][m]
            word = "larger" if paper_sign else "smaller"
            verdict = "–" if hf is None or dij is None else ("holds" if (hf > dij) == paper_sign else "does not hold")
            out.append(f"- Matched guidance, median {METRIC_LABELS[m]}: the paper's HF-MPC is {word} than "
                       f"Dijkstra-MPC ({paper_medians['hf'][m]} vs {paper_medians['dijkstra'][m]}); here "
                       f"{_num(hf)} vs {_num(dij)} — {verdict}.")
    if len(medians) > 2:
        for m in METRICS:
            ours = _ranking({k: v[m] for k, v in medians.items()}, m)
            paper = _ranking({k: paper_medians[k][m] for k in medians}, m)
            sense = "lowest" if LOWER_IS_BETTER[m] else "highest"
            verdict = "holds" if ours == paper else "does not hold"
            only_ipc_moved = ours != paper and [k for k in ours if k != "ipc"] == [k for k in paper if k != "ipc"]
            why = (" only in Adapted IPC's place: IPC is another planner (A* path, corridors, its own MPC weights, "
                   "Δt = 0.1 s, N = 15), so its rank is a system comparison, not a guidance effect") \
                if only_ipc_moved else ""
            out.append(f"- All three methods (IPC for system context), {METRIC_LABELS[m]} ranked {sense} first: "
                       f"paper {', '.join(METHOD_LABELS[k] for k in paper)}; here "
                       f"{', '.join(METHOD_LABELS[k] + ' ' + _num(medians[k][m]) for k in ours)} — the ordering "
                       f"{verdict}{why}.")
    total = {k: f"{v['successes']}/{v['episodes']}" for k, v in s["methods"].items()}
    all_ok = all(v["successes"] == v["episodes"] for v in s["methods"].values())
    out.append(f"- Success: the paper's methods completed all {s['paper']['starts']} starts; here "
               f"{', '.join(f'{METHOD_LABELS[k]} {t}' for k, t in total.items())} — "
               f"{'the same' if all_ok else 'not all'}.")
    same = s.get("same_passage")
    if same is not None and same["pairs"]:
        expected = s["paper"]["same_passage"]["sign"]
        for m in METRICS:
            share = same["differences"][m]["fraction"][expected[m]]
            verdict = "holds for every pair" if share == 1.0 else \
                ("holds for most pairs" if share > 0.5 else "does not hold")
            out.append(f"- Same passage, {METRIC_LABELS[m]}: the paper has Δ {expected[m]} for all "
                       f"{s['paper']['same_passage']['pairs']} pairs; here Δ is {expected[m]} for "
                       f"{share:.0%} of {same['pairs']} pairs — {verdict}.")
    p = s["passages"]
    if "hf" in p["split"] and "dijkstra" in p["split"]:
        concentration = {m: (max(split.values()) / sum(split.values()) if split else math.nan)
                         for m, split in p["split"].items() if m in ("hf", "dijkstra")}
        holds = concentration["hf"] > concentration["dijkstra"]
        out.append(f"- Passage choice: in the paper HF-MPC keeps to one opening (48 of 50) while Dijkstra-MPC splits "
                   f"evenly; here the most used opening takes {concentration['hf']:.0%} of HF-MPC's and "
                   f"{concentration['dijkstra']:.0%} of Dijkstra-MPC's successful episodes — HF-MPC is "
                   f"{'more' if holds else 'not more'} concentrated. Which opening each method takes depends on the "
                   f"gate's placement relative to the starts, and our scene is our own design (the paper's geometry "
                   f"is not published), so counts are not expected to match, only the tendency.")
    return out


# ------------------------------------------------------------------------------------------------------- maze

def maze_section(mz: dict) -> list[str]:
    out = [f"## Maze ({mz['scene']}, {len(mz['starts'])} starts)", "",
           f"One horizon = N·Δt·v_cruise = {mz['horizon_m']:.3f} m. Route = the shortest 26-connected grid route "
           f"from the start's voxel (Dijkstra cost).", ""]
    methods = list(mz["methods"])
    header = ["start", "route [m]", "route [horizons]"]
    for m in methods:
        header += [f"{METHOD_LABELS[m]} outcome", "path [m] / [horizons]", "clearance [m]", "RMS jerk"]
    rows = []
    for row in mz["rows"]:
        cells = [str(row["start_index"]), _num(row["route_m"], 1), _num(row["route_horizons"], 0)]
        for m in methods:
            r = row["methods"].get(m)
            if r is None:
                cells += ["error", "–", "–", "–"]
            else:
                cells += [r["outcome"], f"{_num(r['path_length_m'], 1)} / {_num(r['path_horizons'], 0)}",
                          _num(r["min_clearance_m"]), _num(r["rms_jerk"])]
        rows.append(cells)
    out += _table(header, rows)
    out.append("Path, clearance and jerk of an unsuccessful episode cover its whole (unfinished) trajectory.")
    out.append("")
    return out


def maze_comparison(mz: dict) -> list[str]:
    paper = mz["paper"]
    hf = mz["methods"].get("hf")
    out = []
    if mz["route_m"] is not None:
        lo, hi = mz["route_m"]["min"], mz["route_m"]["max"]
        out.append(f"- Maze routes: paper {paper['route_m']['min']}–{paper['route_m']['max']} m "
                   f"({paper['horizons']['min']}–{paper['horizons']['max']} horizons); here {lo:.1f}–{hi:.1f} m "
                   f"({lo / mz['horizon_m']:.0f}–{hi / mz['horizon_m']:.0f} horizons).")
    if hf is not None:
        verdict = "holds" if hf["successes"] == hf["episodes"] else "does not hold"
        out.append(f"- HF-MPC completed all {paper['hf_successes']} maze starts in the paper; here "
                   f"{hf['successes']}/{hf['episodes']} — {verdict}.")
    others = {m: v for m, v in mz["methods"].items() if m != "hf"}
    if others:
        out.append("- The other methods in the maze (the paper reports HF-MPC only): " + "; ".join(
            f"{METHOD_LABELS[m]} {v['successes']}/{v['episodes']}"
            + (f" ({len(v['errors'])} raised: {v['errors'][0]['error']})" if v["errors"] else "")
            for m, v in others.items()) + ".")
    dij = mz["methods"].get("dijkstra")
    if hf is not None and dij is not None and hf["successes"] and dij["successes"]:
        expected = {"path_length_m": "longer", "min_clearance_m": "larger", "rms_jerk": "lower"}
        parts = []
        for m in METRICS:
            a, b = hf["metrics"][m]["median"], dij["metrics"][m]["median"]
            agrees = (a > b) == (m != "rms_jerk")
            parts.append(f"{METRIC_LABELS[m]} {a:.3f} vs {b:.3f} ({expected[m]}: {'yes' if agrees else 'no'})")
        out.append("- Maze medians, HF-MPC vs Dijkstra-MPC, against the paper's Structured 3-D ordering: "
                   + "; ".join(parts) + ".")
    return out


# ----------------------------------------------------------------------------------------------------- flight

def flight_section(fl: dict) -> list[str]:
    out = [f"## Flight ({fl['scene']}, {fl['runs']} runs of the distributed stack)", ""]
    rows = []
    for k, row in enumerate(fl["rows"]):
        qp = row["qp_ms"] or {}
        rows.append([str(k), "yes" if row["success"] else f"no ({row['failure'] or 'goal not reached'})",
                     f"{_num(qp.get('median'), 2)} / {_num(qp.get('p95'), 2)} / {_num(qp.get('max'), 2)}",
                     f"{_cm(row['tracking_rms_m'])} / {_cm(row['tracking_max_m'])}",
                     _cm(row["min_planned_clearance_m"]), str(row["rejected_updates"]), _missed(row)])
    p = fl["paper"]
    rows.append(["paper", f"{p['successes']}/{p['runs']}",
                 f"{p['qp_ms']['median']} / {p['qp_ms']['p95']} / {p['qp_ms']['max']}",
                 f"{_cm(p['tracking_error_m']['rms'])} / {_cm(p['tracking_error_m']['max'])}",
                 _cm(p["min_planned_clearance_m"]), str(p["rejected_updates"]), str(p["missed_deadlines"])])
    out += _table(["run", "success", "QP ms median / p95 / max", "tracking RMS / max [cm]",
                   "min planned clearance [cm]", "rejected", "missed deadlines"], rows)
    out.append("Here the vehicle is the simulated quadrotor (mocap_sim) and the planner runs on this shared "
               "machine; the paper's vehicle is a real Crazyflie and its QP times are from its flight computer.")
    out.append("")
    return out


def _missed(row: dict) -> str:
    by_service = {k: v for k, v in (row["missed_deadlines_by_service"] or {}).items() if v}
    detail = ", ".join(f"{k} {v}" for k, v in sorted(by_service.items()))
    return f"{row['missed_deadlines']} ({detail})" if detail else str(row["missed_deadlines"])


def _cm(value_m) -> str:
    return "–" if value_m is None else f"{100.0 * value_m:.2f}"


def flight_comparison(fl: dict) -> list[str]:
    if not fl["rows"]:
        return []
    p = fl["paper"]
    rejected = sum(r["rejected_updates"] or 0 for r in fl["rows"])
    missed = sum(r["missed_deadlines"] for r in fl["rows"])
    medians = [r["qp_ms"]["median"] for r in fl["rows"] if r["qp_ms"] and r["qp_ms"]["median"] is not None]
    same = fl["successes"] == fl["runs"] and not rejected and not missed
    out = [f"- Flight: all {p['runs']} paper runs reached the goal with no rejected update and no missed deadline; "
           f"here {fl['successes']}/{fl['runs']} succeeded with {rejected} rejected updates and {missed} missed "
           f"deadlines in total — {'the same' if same else 'not the same'}."]
    if medians:
        out.append(f"- QP solve time: median {min(medians):.2f}–{max(medians):.2f} ms per run here against "
                   f"{p['qp_ms']['median']} ms in the paper (a different QP formulation and machine; both well "
                   f"below the 100 ms period).")
    return out


# ------------------------------------------------------------------------------------------------------ whole

def build_report(results: dict, out_dir: Path) -> str:
    lines = [f"# hfmpc bench {results['command']}", "",
             f"Created {results['created_utc']}; wall time {results['wall_s']:.1f} s on {results['machine']['cpus']} "
             f"CPUs ({results['machine']['platform']}), Python {results['machine']['python']}; "
             + ", ".join(f"{k} {v}" for k, v in results["versions"].items()) + ".", ""]
    notes = results.get("notes") or []
    lines += [f"- {n}" for n in notes] + ([""] if notes else [])
    comparison: list[str] = []
    if "structured" in results:
        lines += structured_section(results["structured"])
        comparison += structured_comparison(results["structured"])
    if "maze" in results:
        lines += maze_section(results["maze"])
        comparison += maze_comparison(results["maze"])
    if "flight" in results:
        lines += flight_section(results["flight"])
        comparison += flight_comparison(results["flight"])
    lines += ["## Comparison with the paper", "", *comparison, "",
              "The paper's scenes are not published; ours are our own designs of the same kind (docs/reference.md), so only "
              "orderings and tendencies are comparable, not the numbers themselves.", "", "## Figures", ""]
    for name, where in results["figures"].items():
        if where.startswith("skipped"):
            lines.append(f"- {name}: {where}")
        else:
            rel = os.path.relpath(where, out_dir)
            lines += [f"### {name}", "", f"![{name}]({rel})", ""]
    errors = results.get("errors") or []
    lines += ["", "## Errors", ""] + ([f"- {e['suite']} {e['method']} start {e['start_index']}: {e['error']}"
                                       for e in errors] or ["None."])
    return "\n".join(lines) + "\n"
