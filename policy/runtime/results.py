"""Summaries, paper-shaped tables and CSV of a rollout result (the dict `run_rollouts` returns).

Compute of a mode = policy wall time + classifier wall time + the time to render the classifier's frames
(what adaptivity costs on top of the policy); simulation time is reported apart. Totals are sums over the
episodes of one inference seed (the paper's "computation time" of a run), then averaged over inference
seeds, with their standard deviation across seeds as the spread.
"""

from __future__ import annotations

import csv
import datetime as _dt
import io
import json
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from policy.atomic import write_text_atomic
from policy.evaluate import mcnemar_exact_p, paired_difference_interval, wilson_interval

RESULT_FORMAT = "dasip-rollouts"
# The fixed-budget frontier: the cheapest uniform budget whose success is within this many points of max's.
FRONTIER_TOLERANCE_POINTS = 2.0
UNIFORM_KINDS = ("max", "min", "fixed", "matched")  # one triple at every step
RESULT_VERSION = 1
TASK_TITLES = {"pusht": "Push T", "lift": "Lift", "can": "Can"}


def now_iso() -> str:
    return _dt.datetime.now(_dt.UTC).isoformat(timespec="seconds")


def code_version() -> str:
    """Package version plus the git commit when run from a checkout (and '-dirty' is not checked: cheap)."""
    from importlib import metadata

    try:
        version = metadata.version("dasip-studio")
    except metadata.PackageNotFoundError:
        version = "0+unknown"
    head = Path(__file__).resolve().parents[2] / ".git" / "HEAD"
    try:
        ref = head.read_text().strip()
        if ref.startswith("ref: "):
            target = head.parent / ref[5:]
            ref = target.read_text().strip() if target.exists() else ""
        if ref:
            version += f"+g{ref[:10]}"
    except OSError:
        pass
    return version


def _sd(values: Sequence[float]) -> float | None:
    return float(np.std(values, ddof=1)) if len(values) > 1 else None


def _ratio(a: float | None, b: float | None) -> float | None:
    if a is None or b is None or b == 0:
        return None
    return float(a / b)


def _per_seed(episodes: Sequence[Mapping[str, Any]]) -> list[dict[str, Any]]:
    """Per inference seed: successes, coverage, calls, NFE and the wall-time totals of its episodes."""
    by_seed: dict[int, list[Mapping[str, Any]]] = {}
    for e in episodes:
        by_seed.setdefault(int(e["sample_seed"]), []).append(e)
    per_seed = []
    for s, eps in sorted(by_seed.items()):
        covs = [e["max_coverage"] for e in eps if e["max_coverage"] is not None]
        row = {
            "sample_seed": s, "episodes": len(eps), "n_success": int(sum(e["success"] for e in eps)),
            "success_rate": float(np.mean([e["success"] for e in eps])),
            "mean_max_coverage": float(np.mean(covs)) if covs else None,
            "calls": int(sum(e["calls"] for e in eps)), "nfe_total": int(sum(e["nfe"] for e in eps)),
        }
        for k in ("policy_s", "classifier_s", "frame_s", "sim_s"):
            row[f"{k}_total"] = float(sum(e[k] for e in eps))
        row["compute_s_total"] = row["policy_s_total"] + row["classifier_s_total"] + row["frame_s_total"]
        per_seed.append(row)
    return per_seed


def _decision_counts(episodes: Sequence[Mapping[str, Any]]) -> dict[str, Any]:
    """Over every logged decision: label and triple histograms, fallbacks, escalations, and how often the label
    (and the raw label) equals the oracle phase where both are known."""
    labels: dict[str, int] = {}
    triples: dict[str, int] = {}
    agree = raw_agree = compared = fallbacks = escalations = 0
    for e in episodes:
        log = e["log"]
        escalations += sum(bool(x) for x in log.get("escalated") or ())  # results before escalation have none
        for lab, raw, ph, tri, fb in zip(log["label"], log["raw_label"], log["phase"], log["triple"],
                                         log["fallback"], strict=True):
            triples[tri] = triples.get(tri, 0) + 1
            if lab is not None:
                labels[lab] = labels.get(lab, 0) + 1
            fallbacks += bool(fb)
            if lab is not None and ph is not None:
                compared += 1
                agree += lab == ph
                raw_agree += raw == ph
    return {"labels": labels, "triples": triples, "agree": agree, "raw_agree": raw_agree, "compared": compared,
            "fallbacks": fallbacks, "escalations": escalations}


def _mode_summary(mode: Mapping[str, Any]) -> dict[str, Any]:
    episodes = mode["episodes"]
    per_seed = _per_seed(episodes)

    def mean_of(key: str) -> float | None:
        vals = [r[key] for r in per_seed if r[key] is not None]
        return float(np.mean(vals)) if vals else None

    def sd_of(key: str) -> float | None:
        return _sd([r[key] for r in per_seed if r[key] is not None])

    n_eps = len(episodes)
    n_steps = int(sum(e["steps"] for e in episodes))
    n_success = int(sum(e["success"] for e in episodes))
    calls = int(sum(e["calls"] for e in episodes))
    nfe = int(sum(e["nfe"] for e in episodes))
    sums = {k: float(sum(e[k] for e in episodes)) for k in ("policy_s", "classifier_s", "frame_s", "sim_s")}
    cycle = sum(sums.values())
    d = _decision_counts(episodes)
    compared, adaptive = d["compared"], mode["kind"] == "adaptive"
    lo, hi = wilson_interval(n_success, n_eps)
    out = {
        "name": mode["name"], "kind": mode["kind"], "title": mode["title"], "triple": mode.get("triple"),
        "episodes": n_eps, "inference_seeds": len(per_seed), "n_success": n_success,
        "success_rate": n_success / n_eps if n_eps else None, "success_sd": sd_of("success_rate"),
        "success_ci95": [lo, hi],
        "mean_max_coverage": mean_of("mean_max_coverage"), "mean_max_coverage_sd": sd_of("mean_max_coverage"),
        "mean_steps": float(np.mean([e["steps"] for e in episodes])) if episodes else None,
        "calls": calls, "calls_per_episode": calls / n_eps if n_eps else None,
        # environment steps per policy call: the execution horizon as run (an episode's last chunk may be cut)
        "actions_per_call": n_steps / calls if calls else None,
        "nfe_total": mean_of("nfe_total"), "nfe_total_sd": sd_of("nfe_total"),
        "nfe_per_episode": nfe / n_eps if n_eps else None, "nfe_per_call": nfe / calls if calls else None,
        "policy_s_total": mean_of("policy_s_total"), "policy_s_total_sd": sd_of("policy_s_total"),
        "classifier_s_total": mean_of("classifier_s_total"), "frame_s_total": mean_of("frame_s_total"),
        "sim_s_total": mean_of("sim_s_total"),
        "compute_s_total": mean_of("compute_s_total"), "compute_s_total_sd": sd_of("compute_s_total"),
        "compute_s_per_episode": (sums["policy_s"] + sums["classifier_s"] + sums["frame_s"]) / n_eps if n_eps
        else None,
        "policy_ms_per_call": 1000 * sums["policy_s"] / calls if calls else None,
        # where the time of a control step goes; on a robot that renders frames anyway, frame_ms is free
        "ms_per_step": ({k.removesuffix("_s"): 1000 * v / n_steps for k, v in sums.items()} if n_steps else None),
        "compute_s_per_episode_frames_free": (sums["policy_s"] + sums["classifier_s"]) / n_eps if n_eps else None,
        "classifier_share": (sums["classifier_s"] + sums["frame_s"]) / cycle if cycle else None,
        "classifier_share_of_compute": _ratio(sums["classifier_s"] + sums["frame_s"],
                                              sums["policy_s"] + sums["classifier_s"] + sums["frame_s"]),
        "label_histogram": dict(sorted(d["labels"].items())),
        "triple_histogram": dict(sorted(d["triples"].items())),
        "oracle_agreement": d["agree"] / compared if compared else None,
        "raw_oracle_agreement": d["raw_agree"] / compared if compared and adaptive else None,
        "fallback_rate": d["fallbacks"] / calls if calls and adaptive else None,
        "escalation_rate": d["escalations"] / calls if calls and adaptive else None,
        "per_seed": per_seed,
    }
    return out


def paired_vs(episodes: Sequence[Mapping[str, Any]], reference: Sequence[Mapping[str, Any]]) -> dict[str, Any] | None:
    """Success of `episodes` against `reference` on the episodes both ran (same env seed, same inference seed).

    Counts of the 2x2 table, the difference in points with its paired 95% interval, and the exact McNemar
    p-value of "no difference". None when the two share no episode.
    """
    ref = {(int(e["sample_seed"]), int(e["seed"])): bool(e["success"]) for e in reference}
    pairs = [(bool(e["success"]), ref[k]) for e in episodes
             if (k := (int(e["sample_seed"]), int(e["seed"]))) in ref]
    if not pairs:
        return None
    both = sum(a and b for a, b in pairs)
    only_this = sum(a and not b for a, b in pairs)
    only_ref = sum(b and not a for a, b in pairs)
    neither = len(pairs) - both - only_this - only_ref
    lo, hi = paired_difference_interval(both, only_this, only_ref, neither)
    return {"pairs": len(pairs), "both": both, "only_this": only_this, "only_reference": only_ref,
            "neither": neither, "diff_points": 100.0 * (only_this - only_ref) / len(pairs),
            "ci95_points": [100.0 * lo, 100.0 * hi], "mcnemar_p": mcnemar_exact_p(only_this, only_ref)}


def summarise(result: Mapping[str, Any]) -> dict[str, Any]:
    """Per mode: success, coverage, NFE and time totals, shares, and the comparisons against max and oracle."""
    modes = {name: _mode_summary(m) for name, m in result["modes"].items()}
    ref_max = modes.get("max")
    ref_oracle = modes.get("oracle")
    for name, s in modes.items():
        if ref_max is not None:
            s["fold_vs_max"] = {
                "nfe": _ratio(ref_max["nfe_total"], s["nfe_total"]),
                "nfe_per_call": _ratio(ref_max["nfe_per_call"], s["nfe_per_call"]),
                "policy_s": _ratio(ref_max["policy_s_total"], s["policy_s_total"]),
                "compute_s": _ratio(ref_max["compute_s_total"], s["compute_s_total"]),
                "compute_s_frames_free": _ratio(ref_max["compute_s_per_episode_frames_free"],
                                                s["compute_s_per_episode_frames_free"]),
            }
            s["success_diff_vs_max"] = (None if s["success_rate"] is None or ref_max["success_rate"] is None
                                        else 100.0 * (s["success_rate"] - ref_max["success_rate"]))
            s["success_vs_max_paired"] = (None if s is ref_max else
                                          paired_vs(result["modes"][name]["episodes"],
                                                    result["modes"]["max"]["episodes"]))
        if ref_oracle is not None:
            s["vs_oracle"] = {"nfe": _ratio(s["nfe_total"], ref_oracle["nfe_total"]),
                              "compute_s": _ratio(s["compute_s_total"], ref_oracle["compute_s_total"])}
    front = frontier(modes, result["modes"])
    if front is not None:
        ref = modes[front["mode"]]
        for name, s in modes.items():
            if s["kind"] in UNIFORM_KINDS:
                continue
            s["vs_frontier"] = {
                "nfe_per_episode": _ratio(ref["nfe_per_episode"], s["nfe_per_episode"]),
                "compute_s": _ratio(ref["compute_s_total"], s["compute_s_total"]),
                "paired": paired_vs(result["modes"][name]["episodes"], result["modes"][front["mode"]]["episodes"]),
            }
    return {"modes": modes, "order": list(result.get("order", modes)), "frontier": front}


def frontier(modes: Mapping[str, Mapping[str, Any]], raw: Mapping[str, Mapping[str, Any]],
             tolerance: float = FRONTIER_TOLERANCE_POINTS) -> dict[str, Any] | None:
    """The cheapest uniform budget (max, min or a fixed triple) whose success, on the episodes it shares with
    max, is at least max's minus `tolerance` points; cost is NFE per episode (calls x NFE per call), so a
    budget that finishes episodes sooner is cheaper. None without max. Every uniform mode is listed as a
    candidate with its difference to max, so a reader sees the whole frontier, not only its cheapest point."""
    if "max" not in modes:
        return None
    candidates = []
    for name, s in modes.items():
        if s["kind"] not in UNIFORM_KINDS or s["nfe_per_episode"] is None:
            continue
        paired = None if name == "max" else paired_vs(raw[name]["episodes"], raw["max"]["episodes"])
        if name != "max" and paired is None:
            continue  # no episode in common with max: not comparable
        diff = 0.0 if paired is None else paired["diff_points"]
        candidates.append({"mode": name, "triple": s["triple"], "success_rate": s["success_rate"],
                           "diff_points": diff, "nfe_per_episode": s["nfe_per_episode"],
                           "nfe_per_call": s["nfe_per_call"], "compute_s_total": s["compute_s_total"],
                           "within": diff >= -tolerance - 1e-9})
    candidates.sort(key=lambda c: (c["nfe_per_episode"], c["mode"] != "max", c["mode"]))
    best = next(c for c in candidates if c["within"])  # max itself is always within
    return {**best, "tolerance_points": tolerance, "candidates": candidates}


# ------------------------------------------------------------------------------------------------ tables


def _f(x: float | None, fmt: str = "{:.2f}") -> str:
    return "-" if x is None else fmt.format(x)


def _pm(x: float | None, sd: float | None, fmt: str = "{:.2f}") -> str:
    if x is None:
        return "-"
    return fmt.format(x) + ("" if sd is None else " ± " + fmt.format(sd))


def _fold(x: float | None) -> str:
    # "14.87x" = max needs 14.87 times this mode's compute (the result page writes it the same way)
    return "-" if x is None else f"{x:.2f}x"


def time_table(result: Mapping[str, Any]) -> str:
    """Computation time per mode (the paper's time table, one row per mode, with NFE beside the seconds)."""
    summ = result["summary"]
    lines = [
        "| Mode | Compute (s) | Policy (s) | Classifier + frames (s) | Fold vs max (time) | NFE / episode "
        "| Calls / episode | NFE / call | Fold vs max (NFE) | Policy ms / call | Classifier share of cycle |",
        "|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for name in summ["order"]:
        s = summ["modes"][name]
        fold = s.get("fold_vs_max") or {}
        clf = None if s["classifier_s_total"] is None else s["classifier_s_total"] + (s["frame_s_total"] or 0)
        lines.append(
            f"| {s['title']} | {_pm(s['compute_s_total'], s['compute_s_total_sd'])} | {_f(s['policy_s_total'])} "
            f"| {_f(clf, '{:.3f}')} | {_fold(fold.get('compute_s'))} | {_f(s['nfe_per_episode'], '{:.0f}')} "
            f"| {_f(s['calls_per_episode'], '{:.1f}')} | {_f(s['nfe_per_call'], '{:.1f}')} | {_fold(fold.get('nfe'))} | {_f(s['policy_ms_per_call'], '{:.1f}')} "
            f"| {_f(None if s['classifier_share'] is None else 100 * s['classifier_share'], '{:.1f}%')} |")
    return "\n".join(lines) + "\n"


def paired_cells(paired: Mapping[str, Any] | None) -> str:
    """'-5.4 to +0.8 | 2 / 6 (p 0.29)': the paired interval, then the discordant episodes and McNemar's p."""
    if not paired:
        return "- | -"
    lo, hi = paired["ci95_points"]
    return (f"{lo:+.1f} to {hi:+.1f} | {paired['only_this']} / {paired['only_reference']} "
            f"(p {paired['mcnemar_p']:.2g})")


def success_table(result: Mapping[str, Any]) -> str:
    """Success per mode with the difference to max (the paper's performance table), coverage and agreement."""
    summ = result["summary"]
    push_t = result.get("env") == "pusht"
    head = "| Mode | Success | 95% CI (pooled) | Diff vs max (points) | Paired 95% CI of diff | Won / lost vs max |"
    sep = "|---|---:|---:|---:|---:|---:|"
    if push_t:
        head += " Mean max coverage |"
        sep += "---:|"
    head += " Labels = oracle phase | Labels used |"
    sep += "---:|---|"
    lines = [head, sep]
    for name in summ["order"]:
        s = summ["modes"][name]
        sr = None if s["success_rate"] is None else 100 * s["success_rate"]
        sd = None if s["success_sd"] is None else 100 * s["success_sd"]
        diff = s.get("success_diff_vs_max")
        row = (f"| {s['title']} | {_pm(sr, sd, '{:.1f}')}% | {100 * s['success_ci95'][0]:.0f}-"
               f"{100 * s['success_ci95'][1]:.0f}% | {'-' if diff is None else f'{diff:+.1f}'} "
               f"| {paired_cells(s.get('success_vs_max_paired'))} |")
        if push_t:
            row += f" {_pm(s['mean_max_coverage'], s['mean_max_coverage_sd'], '{:.3f}')} |"
        hist = s["label_histogram"]
        total = sum(hist.values())
        used = ", ".join(f"{k} {100 * v / total:.0f}%" for k, v in hist.items()) if total else "-"
        agree = s["oracle_agreement"]
        row += f" {_f(None if agree is None else 100 * agree, '{:.0f}%')} | {used} |"
        lines.append(row)
    return "\n".join(lines) + "\n"


def frontier_table(result: Mapping[str, Any]) -> str:
    """Adaptive against max and against the fixed-budget frontier (the cheapest uniform budget within
    FRONTIER_TOLERANCE_POINTS of max), paired on the same episodes. Fold = the reference's cost / this mode's."""
    summ = result["summary"]
    front = summ.get("frontier")
    if front is None:
        return "No max mode in this run: the frontier is defined against max.\n"
    modes = summ["modes"]
    lines = [f"Frontier: **{modes[front['mode']]['title']}**, the cheapest uniform budget within "
             f"{front['tolerance_points']:g} points of max ({len(front['candidates'])} uniform budgets ran).", "",
             "| Mode | Success | Diff vs max (paired 95% CI) | Diff vs frontier (paired 95% CI) | NFE / episode "
             "| NFE fold vs frontier | Compute fold vs frontier | Compute fold vs max |",
             "|---|---:|---:|---:|---:|---:|---:|---:|"]

    def diff_cell(p: Mapping[str, Any] | None) -> str:
        if not p:
            return "-"
        lo, hi = p["ci95_points"]
        return f"{p['diff_points']:+.1f} ({lo:+.1f} to {hi:+.1f})"

    names = ["max", front["mode"]] + [n for n in summ["order"] if modes[n]["kind"] not in UNIFORM_KINDS]
    for name in dict.fromkeys(names):
        s = modes[name]
        vf = s.get("vs_frontier") or {}
        fold = s.get("fold_vs_max") or {}
        lines.append(
            f"| {s['title']} | {_f(100 * s['success_rate'], '{:.1f}')}% | "
            f"{'-' if name == 'max' else diff_cell(s.get('success_vs_max_paired'))} | {diff_cell(vf.get('paired'))} "
            f"| {_f(s['nfe_per_episode'], '{:.0f}')} | {_fold(vf.get('nfe_per_episode'))} "
            f"| {_fold(vf.get('compute_s'))} | {_fold(fold.get('compute_s'))} |")
    lines += ["", "Where a control step's time goes (ms per step; a robot that renders frames anyway pays no frame "
              "time):", "", "| Mode | Policy | Classifier | Classifier's frame | Simulator |", "|---|---:|---:|---:|---:|"]
    for name in dict.fromkeys(names):
        ms = modes[name].get("ms_per_step") or {}
        lines.append(f"| {modes[name]['title']} | " + " | ".join(_f(ms.get(k), "{:.2f}") for k in
                                                                 ("policy", "classifier", "frame", "sim")) + " |")
    lines += ["", "Every uniform budget of the run (the frontier's candidates):", "",
              "| Budget | Success | Diff vs max (points) | NFE / call | Calls / episode | NFE / episode "
              "| Within tolerance |",
              "|---|---:|---:|---:|---:|---:|:---:|"]
    for c in front["candidates"]:
        lines.append(f"| {modes[c['mode']]['title']} | {_f(100 * c['success_rate'], '{:.1f}')}% "
                     f"| {c['diff_points']:+.1f} | {_f(c['nfe_per_call'], '{:.1f}')} "
                     f"| {_f(modes[c['mode']]['calls_per_episode'], '{:.1f}')} "
                     f"| {_f(c['nfe_per_episode'], '{:.0f}')} | {'yes' if c['within'] else 'no'} |")
    return "\n".join(lines) + "\n"


def paper_tables(results: Sequence[Mapping[str, Any]]) -> str:
    """The paper's two tables (one row per task): Min | Max | each adaptive classifier (and oracle)."""
    cols: list[str] = []
    for r in results:
        for name in r["summary"]["order"]:
            if (name in ("min", "max", "oracle") or name.startswith("adaptive:")) and name not in cols:
                cols.append(name)
    order = {"min": 0, "max": 1, "oracle": 3}
    cols.sort(key=lambda c: order.get(c, 2))
    titles = []
    for c in cols:
        for r in results:
            if c in r["summary"]["modes"]:
                titles.append(r["summary"]["modes"][c]["title"])
                break
    head = "| Simulation | " + " | ".join(titles) + " |"
    sep = "|---|" + "---:|" * len(cols)
    t_lines = ["Computation time (s, policy + classifier), fold reduction against max in parentheses", "",
               head, sep]
    s_lines = ["Success rate, difference to max in parentheses", "", head, sep]
    for r in results:
        modes = r["summary"]["modes"]
        trow, srow = [], []
        for c in cols:
            s = modes.get(c)
            if s is None:
                trow.append("-")
                srow.append("-")
                continue
            fold = (s.get("fold_vs_max") or {}).get("compute_s")
            t = _f(s["compute_s_total"])
            trow.append(t if c in ("max", "min") or fold is None else f"{t} (**{_fold(fold)}**)")
            sr = 100 * s["success_rate"]
            diff = s.get("success_diff_vs_max")
            srow.append(f"{sr:.0f}%" if c == "max" or diff is None else f"{sr:.0f}% (**{diff:+.0f}%**)")
        title = TASK_TITLES.get(r.get("env", ""), r.get("env", ""))
        t_lines.append(f"| {title} | " + " | ".join(trow) + " |")
        s_lines.append(f"| {title} | " + " | ".join(srow) + " |")
    return "\n".join(t_lines) + "\n\n" + "\n".join(s_lines) + "\n"


# --------------------------------------------------------------------------------------------------- CSV

MODE_COLUMNS = ("name", "title", "kind", "triple", "episodes", "inference_seeds", "n_success", "success_rate",
                "success_sd", "success_diff_vs_max", "paired_ci95_low", "paired_ci95_high", "won_vs_max",
                "lost_vs_max", "mcnemar_p", "mean_max_coverage", "nfe_total", "nfe_total_sd",
                "nfe_per_episode", "nfe_per_call", "calls_per_episode", "actions_per_call", "policy_s_total", "classifier_s_total", "frame_s_total",
                "sim_s_total", "compute_s_total", "compute_s_total_sd", "policy_ms_per_call", "classifier_share",
                "fold_nfe", "fold_compute_s", "compute_vs_oracle", "oracle_agreement", "fallback_rate",
                "escalation_rate", "is_frontier", "nfe_fold_vs_frontier", "compute_fold_vs_frontier",
                "diff_vs_frontier")
EPISODE_COLUMNS = ("mode", "sample_seed", "seed", "success", "steps", "max_coverage", "final_coverage", "calls",
                   "nfe", "policy_s", "classifier_s", "frame_s", "sim_s", "labels", "video")


def modes_csv(result: Mapping[str, Any]) -> str:
    buf = io.StringIO()
    w = csv.writer(buf)
    w.writerow(MODE_COLUMNS)
    for name in result["summary"]["order"]:
        s = dict(result["summary"]["modes"][name])
        s["fold_nfe"] = (s.get("fold_vs_max") or {}).get("nfe")
        s["fold_compute_s"] = (s.get("fold_vs_max") or {}).get("compute_s")
        s["compute_vs_oracle"] = (s.get("vs_oracle") or {}).get("compute_s")
        paired = s.get("success_vs_max_paired") or {}
        s["paired_ci95_low"], s["paired_ci95_high"] = paired.get("ci95_points") or (None, None)
        s["won_vs_max"], s["lost_vs_max"] = paired.get("only_this"), paired.get("only_reference")
        s["mcnemar_p"] = paired.get("mcnemar_p")
        front = result["summary"].get("frontier") or {}
        s["is_frontier"] = int(front.get("mode") == name) if front else None
        vf = s.get("vs_frontier") or {}
        s["nfe_fold_vs_frontier"], s["compute_fold_vs_frontier"] = vf.get("nfe_per_episode"), vf.get("compute_s")
        s["diff_vs_frontier"] = (vf.get("paired") or {}).get("diff_points")
        w.writerow(["" if s.get(c) is None else s.get(c) for c in MODE_COLUMNS])
    return buf.getvalue()


def episodes_csv(result: Mapping[str, Any]) -> str:
    buf = io.StringIO()
    w = csv.writer(buf)
    w.writerow(EPISODE_COLUMNS)
    for name in result["order"]:
        for e in result["modes"][name]["episodes"]:
            row = {**e, "mode": name,
                   "labels": " ".join(f"{k}:{v}" for k, v in e["labels"].items())}
            w.writerow(["" if row.get(c) is None else row.get(c) for c in EPISODE_COLUMNS])
    return buf.getvalue()


def write_result_files(result: Mapping[str, Any], json_path: Path) -> list[Path]:
    """OUT.json (the whole result) plus OUT.csv (one row per mode) and OUT.episodes.csv, each written atomically;
    the three paths."""
    stem = json_path.with_suffix("")
    paths = [json_path, stem.with_name(stem.name + ".csv"), stem.with_name(stem.name + ".episodes.csv")]
    write_text_atomic(paths[0], json.dumps(result, indent=1) + "\n")
    write_text_atomic(paths[1], modes_csv(result))
    write_text_atomic(paths[2], episodes_csv(result))
    return paths


def steps_along_episode(result: Mapping[str, Any], mode: str, seed: int, sample_seed: int | None = None,
                        ) -> dict[str, list[Any]]:
    """The per-control-step log of one episode (for the compute-per-step plot coloured by label)."""
    for e in result["modes"][mode]["episodes"]:
        if e["seed"] == seed and (sample_seed is None or e["sample_seed"] == sample_seed):
            return e["log"]
    raise KeyError(f"mode {mode!r} has no episode with seed {seed}")


# ------------------------------------------------------------------------------------------------- plots


def plot_compute_along_episode(result: Mapping[str, Any], mode: str, seed: int, path: str | Path,
                               sample_seed: int | None = None) -> Path:
    """NFE of every control step of one episode, each bar coloured by the step's label (PNG)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from policy.runtime.video import LABEL_COLOURS

    log = steps_along_episode(result, mode, seed, sample_seed)
    labels = [lab or "-" for lab in log["label"]]
    colours = [tuple(c / 255 for c in LABEL_COLOURS.get(lab, (90, 90, 90))) for lab in labels]
    from matplotlib.patches import Patch

    fig, ax = plt.subplots(figsize=(8, 3), dpi=110)
    ax.bar(log["t"], log["nfe"], width=6, color=colours, align="edge")
    if log["nfe"] and max(log["nfe"]) >= 20 * max(1, min(log["nfe"])):
        ax.set_yscale("log")
    handles = [Patch(color=tuple(c / 255 for c in LABEL_COLOURS.get(lab, (90, 90, 90))), label=lab)
               for lab in dict.fromkeys(labels)]
    ax.set_xlabel("environment step")
    ax.set_ylabel("NFE of the policy call")
    ax.set_title(f"{result['summary']['modes'][mode]['title']}: episode seed {seed}")
    ax.legend(handles=handles, title="label", ncols=6, fontsize=8)
    fig.tight_layout()
    out = Path(path)
    fig.savefig(out)
    plt.close(fig)
    return out


def plot_success_vs_compute(result: Mapping[str, Any], path: str | Path) -> Path:
    """Success rate against compute (policy + classifier seconds) of every mode, log x axis (PNG)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6.5, 4.2), dpi=110)
    for name in result["summary"]["order"]:
        s = result["summary"]["modes"][name]
        x, y = s["compute_s_total"], 100 * s["success_rate"]
        xerr = s["compute_s_total_sd"] or 0.0
        yerr = 100 * (s["success_sd"] or 0.0)
        ax.errorbar([x], [y], xerr=[xerr], yerr=[yerr], fmt="o", capsize=3, label=s["title"])
    ax.set_xscale("log")
    ax.set_xlabel("compute per run of episodes (s, policy + classifier)")
    ax.set_ylabel("success (%)")
    ax.set_ylim(-5, 105)  # a fixed 0-100 scale: equal successes otherwise get an axis like -0.04..0.04
    ax.set_title(f"{TASK_TITLES.get(result.get('env', ''), result.get('env', ''))}: success vs compute")
    ax.legend(fontsize=7)
    fig.tight_layout()
    out = Path(path)
    fig.savefig(out)
    plt.close(fig)
    return out
