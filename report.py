"""Protocol constants, per-run cells (aggregation), the progress bar, and outputs: results.json, tables.md (Tables I,
II, V), figures."""
from __future__ import annotations

import json
import os
import sys
import time

import numpy as np

from metrics import (OUTCOME_FELL, OUTCOME_LEFT_LANE, OUTCOME_NAMES, OUTCOME_STALLED, OUTCOME_SUCCESS, cca,
                     effective_rank, linear_probe_r2, mean_std, pc_correlation, pca, singular_values)


# ==============================================================================================
# Evaluation protocol (the paper states none; docs/choices.md, "Evaluation protocol")
# ==============================================================================================
ROOT = os.path.dirname(os.path.abspath(__file__))
PAPER_RESULTS = os.path.join(ROOT, "paper_results.json")
RESULTS_FORMAT = 1


def _lane(tread, riser, num_steps, riser_noise=0.0, tread_noise=0.0, lip=0.0) -> dict:
    return {"tread": float(tread), "riser": float(riser), "num_steps": int(num_steps),
            "riser_noise": float(riser_noise), "tread_noise": float(tread_noise), "lip": float(lip)}


PROTOCOL = {
    # Table II grid: every (tread, riser) is one lane of straight ascending stairs.
    "treads_m": [0.26, 0.32, 0.35],
    "risers_m": [0.12, 0.16, 0.18, 0.20],
    "num_steps": 10,                 # ascending steps per flight (at least 10)
    "command_vx_m_s": 0.5,           # fixed forward command, heading held at +x (yaw rate 0 without heading mode)
    "goal_past_top_m": 0.5,          # success line: this far onto the top landing
    "time_factor": 2.0,              # time limit = factor x (start-to-goal distance / command)
    "motion_window_before_m": 0.5,   # motion metrics count from this far before the first riser
    # Table V style scenes (the paper's real-world tests, commands from §IV-D).
    "table5": {
        "irregular_16cm": {"lane": _lane(0.30, 0.16, 10, riser_noise=0.008, tread_noise=0.005, lip=0.01),
                           "command_vx_m_s": 0.3, "friction": [0.55, 0.75]},
        "flight_20cm": {"lane": _lane(0.30, 0.20, 13), "command_vx_m_s": 0.2, "friction": [0.2, 0.4]},
    },
    # Flat-ground tracking: training commands, one 20 s episode per robot.
    "flat": {"episode_s": 20.0},
    # Stand-up test (§IV-A's four fallen starts, recovery.py): upright held hold_s within limit_s of the start.
    "recovery": {"states": ["front", "back", "left", "right"], "hold_s": 1.0, "limit_s": 5.0},
    # Representation probe (Table I, PCA figure).
    "probe": {"risers_m": [round(0.02 * k, 2) for k in range(11)], "tread_m": 0.30, "num_steps": 10,
              "start_before_first_riser_m": 0.3, "window_before_first_riser_m": 0.5,
              "sample_every_steps": 2, "train_frac": 0.7, "ridge_alpha": 1e-3,
              "min_robots_fit": 100},        # fewer probe robots per run: no linear probe R², no CCA (fits)
}


def grid_lanes(risers: list, treads: list) -> list:
    """Lanes of the Table II grid at these risers and treads (m), tread-major."""
    return [_lane(t, r, PROTOCOL["num_steps"]) for t in treads for r in risers]


class EvalError(Exception):
    """A user-facing failure, printed as one line without a traceback."""


def load_paper_results() -> dict:
    """The paper's published numbers (Tables I, II, V)."""
    with open(PAPER_RESULTS) as f:
        return json.load(f)


# Checkpoint variant (dynawm.variant_name) -> key of the paper's rows in paper_results.json.
PAPER_KEYS = {"dynawm-res-mt": "ours", "dynawm-off-mt": "wo_wm", "dynawm-res-nomt": "wo_mt",
              "rma": "rma", "cts": "cts", "robust": "robust"}


def method_label(variant: str, paper: dict) -> str:
    """The paper's name for a variant where it has one (e.g. 'Ours (w/o MT)'), else the variant."""
    key = PAPER_KEYS.get(variant)
    return paper["methods"][key] if key else variant


def grid_risers(results: dict) -> list:
    """The risers (m) of a result's Table II grid (older results.json: the paper's)."""
    return results["protocol"].get("risers_m", PROTOCOL["risers_m"])


# ----------------------------------------------------------------------------------------------
# Aggregation: one run's outcomes and probe samples -> the tables' cells (mean +- std over runs)
# ----------------------------------------------------------------------------------------------
def representation_metrics(samples: dict) -> dict:
    """Table I metrics of one run's probe samples; None where there are too few samples."""
    pp = PROTOCOL["probe"]
    robots = len(np.unique(samples["agent"]))
    out = {"num_samples": int(len(samples["height"])), "num_robots": int(robots)}
    enough = out["num_samples"] >= 10 and robots >= 2
    # a fitted map (ridge probe, CCA) on few robots reads their noise: CCA was 1.00 on 11 (docs/choices.md)
    fit = enough and robots >= pp["min_robots_fit"]
    for enc in ("teacher", "student"):
        z = samples.get(enc)
        if z is None:
            continue
        m = {}
        for target in ("height", "friction"):
            y = samples[target]
            m[target] = {
                "pc_corr": pc_correlation(z, y) if enough else None,
                "linear_probe": (linear_probe_r2(z, y, groups=samples["agent"], train_frac=pp["train_frac"],
                                                 alpha=pp["ridge_alpha"]) if fit else None)}
        m["effective_rank"] = effective_rank(z) if enough else None
        m["singular_values"] = singular_values(z).tolist() if enough else None
        out[enc] = m
    if samples.get("teacher") is not None and samples.get("student") is not None:
        rho = cca(samples["student"], samples["teacher"]) if fit else None
        out["cca"] = {"first": float(rho[0]) if fit else None, "mean": float(rho.mean()) if fit else None,
                      "all": rho.tolist() if fit else None}
    return out


def _nan(x):
    return np.nan if x is None else x


def aggregate_representation(per_run: list) -> dict:
    """Mean +- std over runs of every Table I number."""
    first = per_run[0]
    out = {"num_samples_per_run": [r["num_samples"] for r in per_run],
           "num_robots_per_run": [r["num_robots"] for r in per_run]}
    for enc in ("teacher", "student"):
        if enc not in first:
            continue
        e = {t: {k: mean_std([_nan(r[enc][t][k]) for r in per_run]) for k in ("pc_corr", "linear_probe")}
             for t in ("height", "friction")}
        e["effective_rank"] = mean_std([_nan(r[enc]["effective_rank"]) for r in per_run])
        spectra = [r[enc]["singular_values"] for r in per_run if r[enc]["singular_values"] is not None]
        e["singular_values_mean"] = np.mean(spectra, axis=0).tolist() if spectra else None
        out[enc] = e
    if "cca" in first:
        out["cca"] = {k: mean_std([_nan(r["cca"][k]) for r in per_run]) for k in ("first", "mean")}
    return out


def _rate(outcomes: np.ndarray, code: int) -> float:
    return 100.0 * float(np.mean(outcomes == code)) if outcomes.size else np.nan


def _nanmean(x) -> float:
    x = np.asarray(x, dtype=np.float64)
    return float(np.nanmean(x)) if np.isfinite(x).any() else np.nan


def stairs_cell(runs: list, select) -> dict:
    """Success/failure rates (%) and motion metrics, mean +- std over runs, of the robots that
    `select(run) -> mask` picks in each run."""
    cell = {}
    for code in (OUTCOME_SUCCESS, OUTCOME_FELL, OUTCOME_STALLED, OUTCOME_LEFT_LANE):
        vals = [_rate(r["outcome"][select(r)], code) for r in runs]
        cell[OUTCOME_NAMES[code]] = mean_std(vals)
        if code == OUTCOME_SUCCESS:
            cell["success_per_run"] = vals
    for k in ("e_smooth", "e_acc", "e_engy"):
        cell[k] = mean_std([_nanmean(r["motion"][k][select(r)]) for r in runs])
    cell["time_to_goal_s"] = mean_std([_nanmean(np.where(r["outcome"] == OUTCOME_SUCCESS, r["time_s"], np.nan)
                                                [select(r)]) for r in runs])
    # where the failures stopped: risers both wheels had passed, pooled over runs (a histogram over 0..steps)
    if all("risers_passed" in r for r in runs):
        failed = np.concatenate([r["risers_passed"][select(r) & (r["outcome"] != OUTCOME_SUCCESS)] for r in runs])
        cell["failures_risers_passed"] = {
            "median": float(np.median(failed)) if failed.size else None,
            "histogram": np.bincount(failed, minlength=int(failed.max(initial=0)) + 1).tolist()}
    cell["robots_per_run"] = int(select(runs[0]).sum())
    return cell


# ----------------------------------------------------------------------------------------------
# Progress of an evaluation: the bar, and the wall time and work that results.json's "timing" reports
# ----------------------------------------------------------------------------------------------
class Progress:
    """One tqdm bar over a whole evaluation, in policy steps with an ETA; a section that ends before its
    planned steps (every robot decided) fills the rest of its share at its end. It also keeps, per section
    kind, the wall time and the robot control steps simulated (the work: frozen robots cost none)."""

    def __init__(self, total: int, enabled: bool = True):
        from tqdm import tqdm
        self.bar = tqdm(total=total, unit="step", disable=not enabled, dynamic_ncols=True, file=sys.stderr)
        self.left, self.kind, self.t0 = 0, None, time.perf_counter()
        self.wall_s, self.robot_steps = {}, {}

    def section(self, name: str, planned: int, kind: str) -> "Progress":
        self.end()
        self.left, self.kind, self.t0 = planned, kind, time.perf_counter()
        self.bar.set_description(name)
        return self

    def step(self, robots: int) -> None:
        """One policy step of `robots` simulated robots."""
        self.robot_steps[self.kind] = self.robot_steps.get(self.kind, 0) + int(robots)
        if self.left > 0:
            self.bar.update(1)
            self.left -= 1

    def end(self) -> None:
        if self.kind is not None:
            self.wall_s[self.kind] = self.wall_s.get(self.kind, 0.0) + time.perf_counter() - self.t0
        self.bar.update(self.left)
        self.left, self.kind = 0, None

    def close(self) -> None:
        self.end()
        self.bar.close()


# ----------------------------------------------------------------------------------------------
# Output: results.json, tables.md, figures
# ----------------------------------------------------------------------------------------------
def _json_default(x):
    if isinstance(x, np.ndarray):
        return x.tolist()
    if isinstance(x, np.generic):
        return x.item()
    raise TypeError(f"not JSON serializable: {type(x).__name__}")


def _clean_nan(x):
    """nan/inf -> None, recursively, so results.json is strict JSON."""
    if isinstance(x, dict):
        return {k: _clean_nan(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_clean_nan(v) for v in x]
    if isinstance(x, (float, np.floating)) and not np.isfinite(x):
        return None
    return x


def write_json(path: str, obj) -> None:
    """Strict JSON (nan written as null)."""
    with open(path, "w") as f:
        json.dump(_clean_nan(json.loads(json.dumps(obj, default=_json_default))), f, indent=1)


def read_results(path: str) -> dict:
    """A results.json of evaluate.py (format RESULTS_FORMAT), every failure an EvalError."""
    try:
        with open(path) as f:
            res = json.load(f)
    except (OSError, json.JSONDecodeError) as e:
        raise EvalError(f"cannot read results file {path}: {e}") from None
    if not isinstance(res, dict) or res.get("format_version") != RESULTS_FORMAT or "robot" not in res:
        raise EvalError(f"{path} is not a results.json of evaluate.py")
    return res


def _fmt(ms: dict | None, digits: int, spec: str = "f") -> str:
    """mean ± std with `digits` decimals (spec "f") or significant digits in scientific notation ("e")."""
    if not ms or ms.get("mean") is None:
        return "–"
    if ms.get("std") is None:
        return f"{ms['mean']:.{digits}{spec}}"
    return f"{ms['mean']:.{digits}{spec}} ± {ms['std']:.{digits}{spec}}"


def _fmt_paper(pair, digits: int) -> str:
    return "–" if pair is None else f"{pair[0]:.{digits}f} ± {pair[1]:.{digits}f}"


def _paper_row(paper: dict, *keys):
    node = paper
    for k in keys:
        if not isinstance(node, dict) or k not in node:
            return None
        node = node[k]
    return node


def quick_label(results: dict) -> str:
    """'' for the paper's protocol, else what a reader must know about a reduced run: 'quick (n = ...)'."""
    pr = results["protocol"]
    if pr.get("max_time_s"):                        # results.json of the older --quick, episodes capped
        return f"quick, episodes capped at {pr['max_time_s']:.0f} s"
    if not pr.get("quick"):
        return ""
    return f"quick (n = {pr['agents_per_lane']} robots per cell, {pr['runs']} run{'s' if pr['runs'] != 1 else ''})"


def _name(results: dict) -> str:
    """The method label, with the quick label where the run was reduced: in every row and legend."""
    pr = results["protocol"]
    if pr.get("max_time_s"):
        return f"{results['method_label']} [quick, capped]"
    return f"{results['method_label']} [quick, n = {pr['agents_per_lane']}]" if pr.get("quick") else results["method_label"]


def treads_of(results: dict) -> list:
    """The treads (m) of a result's Table II grid (older results.json: the paper's)."""
    return results["protocol"].get("treads_m", PROTOCOL["treads_m"])


def _with_stairs(results_list: list) -> list:
    """The results that hold the stairs grid and Table V (neither --probe-only nor --flat-only ones)."""
    return [r for r in results_list if "success" in r]


def tables_markdown(results_list: list, paper: dict) -> str:
    """Tables I and II in the paper's layout (mean ± std over runs), plus the collapse
    diagnostics, the Table V style scenes and motion quality per riser; the paper's published
    numbers sit in reference columns where the paper has that method."""
    out = ["# DynaWM evaluation", ""]
    for r in results_list:
        pr = r["protocol"]
        out.append(f"- **{r['method_label']}** (`{r['variant']}`, iteration {r['iteration']}, policy {r['policy']}): "
                   f"`{r['checkpoint']}`; {pr['runs']} run{'s' if pr['runs'] != 1 else ''} x {pr['agents_per_lane']} agents"
                   + (f"; **{quick_label(r)}: not the paper's protocol (5 runs x 150 robots, 3 treads)**"
                      if quick_label(r) else "")
                   + ("; representation probe only (--probe-only)" if pr.get("probe_only") else "")
                   + ("; flat-ground test only (--flat-only)" if pr.get("flat_only") else "")
                   + ("; stand-up test only (--recovery-only)" if pr.get("recovery_only") else ""))
    out += ["", "Mean ± std over runs (std omitted for a single run). Paper columns: the published numbers "
            "(paper_results.json); protocol in docs/choices.md.", ""]

    probed = [r for r in results_list if "representation" in r]     # none in --flat-only results
    if probed:
        out += _representation_tables(probed, paper)

    full = _with_stairs(results_list)
    if not full:   # a --flat-only or --recovery-only result holds nothing else
        out += _flat_table(results_list) + [""] + _recovery_table(results_list)
        return "\n".join(out)
    risers = _common_risers(full)
    paper_risers = [h / 100 for h in paper.get("table2", {}).get("risers_cm", [])]
    out += ["", "## Table II: success rate (%) ↑", "",
            "| Method | Step width | " + " | ".join(f"{100 * h:.0f} cm" for h in risers) + " | "
            + " | ".join(f"Paper {100 * h:.0f}" for h in risers) + " |",
            "|---|---|" + "---|" * (2 * len(risers))]
    for r in full:
        cells = {(c["tread"], c["riser"]): c for c in r["success"]["grid"]}
        pk = r.get("paper_key")
        for tread in sorted(treads_of(r), reverse=True):  # the paper lists 35, 32, 26 cm
            ours = [_fmt(cells[(tread, h)]["success"], 1) for h in risers]
            ref = _paper_row(paper, "table2", "success", pk, f"{100 * tread:.0f}") if pk else None
            refs = [_fmt_paper(_at_riser(ref, paper_risers, h), 1) for h in risers]
            out.append(f"| {_name(r)} | {100 * tread:.0f} cm | " + " | ".join(ours) + " | "
                       + " | ".join(refs) + " |")

    flat = _flat_table(results_list)
    out += [""] + flat if flat else []
    rec = _recovery_table(results_list)
    out += [""] + rec if rec else []

    out += ["", "## Table V style scenes (simulated; the paper's were on the real robot, 5 trials)", "",
            "| Scene | Method | Riser (cm) | Friction | Command (m/s) | Success (%) | E_smooth ↓ | E_acc ↓ | E_engy ↓ "
            "| Paper success | Paper E_smooth |", "|---|---|---|---|---|---|---|---|---|---|---|"]
    for name in PROTOCOL["table5"]:
        for r in full:
            sc = r["table5"][name]
            ln = sc["lane"]
            pk = r.get("paper_key")
            ref = _paper_row(paper, "table5", name, pk) if pk else None
            rs = f"{ref['success'][0]}/{ref['success'][1]}" if ref else "–"
            re_ = _fmt_paper(ref["e_smooth"], 2) if ref else "–"
            riser = f"{100 * ln['riser']:.0f}" + (f" ± {100 * ln['riser_noise']:.1f}" if ln["riser_noise"] else "")
            out.append(f"| {name} | {_name(r)} | {riser} | U({sc['friction'][0]}, {sc['friction'][1]}) | "
                       f"{sc['command_vx_m_s']} | {_fmt(sc['success'], 1)} | {_fmt(sc['e_smooth'], 2, 'e')} | "
                       f"{_fmt(sc['e_acc'], 2)} | {_fmt(sc['e_engy'], 1)} | {rs} | {re_} |")

    out += ["", "## Motion quality per riser height (all treads; Fig. \"motion quality\")", "",
            "| Method | Riser (cm) | Success (%) | Fell (%) | Stalled (%) | Left lane (%) | E_smooth (rad², per step) ↓ "
            "| E_acc (m/s²) ↓ | E_engy (W) ↓ |", "|---|---|---|---|---|---|---|---|---|"]
    for r in full:
        for h in risers:
            c = r["success"]["by_riser"][f"{h:.2f}"]
            out.append(f"| {_name(r)} | {100 * h:.0f} | {_fmt(c['success'], 1)} | {_fmt(c['fell'], 1)} | "
                       f"{_fmt(c['stalled'], 1)} | {_fmt(c['left_lane'], 1)} | {_fmt(c['e_smooth'], 2, 'e')} | "
                       f"{_fmt(c['e_acc'], 2)} | {_fmt(c['e_engy'], 1)} |")
    out += _risers_passed_table(full)
    out.append("")
    return "\n".join(out)


def _representation_tables(probed: list, paper: dict) -> list:
    """Lines of Table I and the dimensional-collapse diagnostics, one row per result and encoder."""
    out = ["## Table I: representations (PCA analysis)", "",
            "| Target | Encoder | PC-Corr. ↑ | Linear Prob. ↑ | CCA ↑ | Paper PC-Corr. | Paper Linear Prob. | Paper CCA |",
            "|---|---|---|---|---|---|---|---|"]
    for target, tname in (("height", "Height"), ("friction", "Friction")):
        for enc, ename in (("teacher", "Tea."), ("student", "Stu.")):
            for r in probed:
                rep = r["representation"]
                if enc not in rep:
                    continue
                cca_ = _fmt(rep.get("cca", {}).get("first"), 2) if enc == "student" else "–"
                pk = r.get("paper_key")
                ref = _paper_row(paper, "table1", target, enc, pk) if pk else None
                ref = ref or {}
                out.append(f"| {tname} | {ename} ({_name(r)}) | {_fmt(rep[enc][target]['pc_corr'], 2)} | "
                           f"{_fmt(rep[enc][target]['linear_probe'], 2)} | {cca_} | "
                           f"{_fmt_paper(ref.get('pc_corr'), 2)} | {_fmt_paper(ref.get('linear_probe'), 2)} | "
                           f"{_fmt_paper(ref.get('cca'), 2)} |")
    out += ["", "CCA: first canonical correlation between student and teacher latents (the paper's "
            "\"maximum correlation\"); it does not depend on the target, so both blocks show the same value.",
            f"The linear probe and CCA are fitted maps: they are given only for runs with at least "
            f"{PROTOCOL['probe']['min_robots_fit']} probe robots (fewer: –). Probe robots per run: "
            + "; ".join(f"{_name(r)} {', '.join(str(n) for n in r['representation'].get('num_robots_per_run', ['?']))}"
                        for r in probed) + ".", ""]

    out += ["## Dimensional-collapse diagnostics (not in the paper)", "",
            "| Encoder | Effective rank ↑ | CCA first | CCA mean over components ↑ | Top-5 singular values (share of total) | Samples per run |",
            "|---|---|---|---|---|---|"]
    for r in probed:
        rep = r["representation"]
        for enc, ename in (("teacher", "Tea."), ("student", "Stu.")):
            if enc not in rep:
                continue
            sv = rep[enc]["singular_values_mean"]
            share = ", ".join(f"{v / sum(sv):.2f}" for v in sv[:5]) if sv and sum(sv) > 0 else "–"
            c = rep.get("cca", {}) if enc == "student" else {}
            out.append(f"| {ename} ({_name(r)}) | {_fmt(rep[enc]['effective_rank'], 2)} | "
                       f"{_fmt(c.get('first'), 2)} | {_fmt(c.get('mean'), 2)} | {share} | "
                       f"{', '.join(str(n) for n in rep['num_samples_per_run'])} |")
    return out


def _flat_table(results_list: list) -> list:
    """Lines of the flat-ground tracking table, one row per result that holds a flat-ground test."""
    rows = [r for r in results_list if "flat" in r]
    if not rows:
        return []
    out = ["## Flat-ground tracking (training commands, one 20 s episode per robot)", "",
           "| Method | v_x tracking (fraction of max) ↑ | ω_z tracking (fraction of max) ↑ | Fell (%) ↓ |",
           "|---|---|---|---|"]
    for r in rows:
        f = r["flat"]
        out.append(f"| {_name(r)} | {_fmt(f['tracking_lin_vel'], 3)} | {_fmt(f['tracking_ang_vel'], 3)} | "
                   f"{_fmt(f['fell'], 1)} |")
    return out


def _risers_passed_table(full: list) -> list:
    """Lines of the failures' risers passed per Table II cell: the first riser against the chain."""
    cells = [(r, c) for r in full for c in r["success"]["grid"] if "failures_risers_passed" in c]
    if not cells:
        return []
    out = ["", "## Where the failures stopped (risers both wheels had passed, all runs pooled)", "",
           "| Method | Riser × step width | Failures | Median | Histogram (0, 1, 2, … risers) |", "|---|---|---|---|---|"]
    for r, c in cells:
        f = c["failures_risers_passed"]
        median = "–" if f["median"] is None else f"{f['median']:g}"
        out.append(f"| {_name(r)} | {100 * c['riser']:.0f} × {100 * c['tread']:.0f} cm | {sum(f['histogram'])} | "
                   f"{median} | {' '.join(str(k) for k in f['histogram'])} |")
    return out


def _recovery_table(results_list: list) -> list:
    """Lines of the stand-up table (§IV-A's fallen starts), a row per result and state."""
    rows = [r for r in results_list if "recovery" in r]
    if not rows:
        return []
    p = PROTOCOL["recovery"]
    out = [f"## Standing up from a fall (upright held {p['hold_s']:g} s within {p['limit_s']:g} s; not a table of "
           "the paper)", "", "| Method | Start | Success (%) ↑ | Time to upright (s) | Robots per run |",
           "|---|---|---|---|---|"]
    for r in rows:
        for state, c in r["recovery"].items():
            out.append(f"| {_name(r)} | {state} | {_fmt(c['success'], 1)} | {_fmt(c['time_to_upright_s'], 2)} | "
                       f"{c['robots_per_run']} |")
    return out + [""]


def _plt():
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    return plt


def plot_pca(samples: dict, encoder: str, path: str, title: str, max_points: int = 5000, seed: int = 0) -> None:
    """PC1 x PC2 scatter of one encoder's probe latents, coloured by height and by friction."""
    plt = _plt()
    fig, axes = plt.subplots(1, 2, figsize=(10, 4.2))
    z = samples[encoder]
    n = len(samples["height"])
    if n >= 3:
        idx = np.random.default_rng(seed).permutation(n)[:max_points]
        scores, _, var = pca(z, 2)
        frac = var / max(np.var(z - z.mean(0), axis=0, ddof=1).sum(), 1e-300)
        for ax, key, cmap, label in ((axes[0], "height", "viridis", "riser height (m)"),
                                     (axes[1], "friction", "plasma", "friction coefficient")):
            sc = ax.scatter(scores[idx, 0], scores[idx, 1] if scores.shape[1] > 1 else 0 * idx,
                            c=samples[key][idx], cmap=cmap, s=4, alpha=0.7)
            fig.colorbar(sc, ax=ax, label=label)
            ax.set_xlabel(f"PC1 ({100 * frac[0]:.0f}% var)")
            ax.set_ylabel(f"PC2 ({100 * frac[1]:.0f}% var)" if len(frac) > 1 else "PC2")
            r = pc_correlation(z, samples[key])
            ax.set_title(f"coloured by {key}: PC-Corr {r:.2f}")
    else:
        for ax in axes:
            ax.text(0.5, 0.5, "too few probe samples", ha="center", va="center", transform=ax.transAxes)
    fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _errorbar(ax, xs, cells, key, label, scale=1.0):
    m = [np.nan if c[key]["mean"] is None else c[key]["mean"] * scale for c in cells]
    s = [0.0 if c[key]["std"] is None else c[key]["std"] * scale for c in cells]
    ax.errorbar(xs, m, yerr=s, marker="o", capsize=3, label=label)


def _common_risers(results_list: list) -> list:
    """The grid risers shared by every result; different grids cannot share one table."""
    risers = grid_risers(results_list[0])
    for r in results_list[1:]:
        if len(grid_risers(r)) != len(risers) or not np.allclose(grid_risers(r), risers):
            raise EvalError(f"results have different Table II risers: {risers} and {grid_risers(r)} "
                            f"({r['checkpoint']}); evaluate them with the same --risers")
    return risers


def _at_riser(ref, paper_risers: list, h: float):
    """The paper's value at riser h (None where the paper has no such riser or no row)."""
    if not ref:
        return None
    hits = [i for i, ph in enumerate(paper_risers) if abs(ph - h) < 1e-6]
    return ref[hits[0]] if hits else None


def plot_success(results_list: list, path: str) -> None:
    """Success rate against riser height: one line per tread (single method) or per method."""
    plt = _plt()
    fig, ax = plt.subplots(figsize=(5.5, 4))
    risers = _common_risers(results_list)
    xs = [100 * h for h in risers]
    if len(results_list) == 1:
        r = results_list[0]
        for tread in sorted(treads_of(r), reverse=True):
            cells = [next(c for c in r["success"]["grid"] if c["tread"] == tread and c["riser"] == h) for h in risers]
            _errorbar(ax, xs, cells, "success", f"tread {100 * tread:.0f} cm")
        ax.set_title(_name(r))
    else:
        for r in results_list:
            _errorbar(ax, xs, [r["success"]["by_riser"][f"{h:.2f}"] for h in risers], "success", _name(r))
        ax.set_title("all treads")
    ax.set_xlabel("riser height (cm)")
    ax.set_ylabel("success rate (%)")
    ax.set_ylim(-5, 105)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def plot_motion(results_list: list, path: str) -> None:
    """E_smooth, E_acc, E_engy against riser height, one line per method."""
    plt = _plt()
    fig, axes = plt.subplots(1, 3, figsize=(13, 3.8))
    risers = _common_risers(results_list)
    xs = [100 * h for h in risers]
    for ax, key, ylabel in ((axes[0], "e_smooth", "E_smooth (rad² per step)"), (axes[1], "e_acc", "E_acc (m/s²)"),
                            (axes[2], "e_engy", "E_engy (W)")):
        for r in results_list:
            _errorbar(ax, xs, [r["success"]["by_riser"][f"{h:.2f}"] for h in risers], key, _name(r))
        ax.set_xlabel("riser height (cm)")
        ax.set_ylabel(ylabel)
        ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def plot_spectrum(results_list: list, path: str) -> None:
    """Normalized singular-value spectra of the probe latents (log scale): collapse shows as a
    spectrum that drops after a few components."""
    plt = _plt()
    fig, ax = plt.subplots(figsize=(5.5, 4))
    for r in results_list:
        for enc, style in (("teacher", "--"), ("student", "-")):
            sv = r.get("representation", {}).get(enc, {}).get("singular_values_mean")
            if sv and sum(sv) > 0:
                sv = np.asarray(sv)
                ax.semilogy(np.arange(1, sv.size + 1), sv / sv.sum(), style, marker=".",
                            label=f"{enc} ({_name(r)})")
    ax.set_xlabel("component")
    ax.set_ylabel("singular value / sum")
    ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def save_latents(path: str, probe_runs: list) -> None:
    """DIR/latents.npz: teacher and student latents, height and friction labels, run and agent."""
    cat = lambda key: np.concatenate([p[key] for p in probe_runs])  # noqa: E731
    d = probe_runs[0]["teacher"].shape[1] if probe_runs[0]["teacher"] is not None else \
        probe_runs[0]["student"].shape[1]
    arrays = {"height": cat("height").astype(np.float32), "friction": cat("friction").astype(np.float32),
              "run": np.concatenate([np.full(len(p["height"]), i) for i, p in enumerate(probe_runs)]).astype(np.int32),
              "agent": cat("agent").astype(np.int32), "step": cat("step").astype(np.int32)}
    for enc in ("teacher", "student"):
        # a variant without this encoder stores an empty (0, d) array
        arrays[enc] = (cat(enc).astype(np.float32) if probe_runs[0][enc] is not None
                       else np.zeros((0, d), np.float32))
    np.savez_compressed(path, **arrays)


def _plot_figures(out_dir: str, results_list: list) -> list:
    """The success, motion and spectrum figures into out_dir (success and motion only from results
    with a stairs grid, the spectrum only from those with a probe); returns the file names."""
    files = []
    full = _with_stairs(results_list)
    if full:
        plot_success(full, os.path.join(out_dir, "success_vs_riser.png"))
        plot_motion(full, os.path.join(out_dir, "motion_vs_riser.png"))
        files += ["success_vs_riser.png", "motion_vs_riser.png"]
    if any("representation" in r for r in results_list):
        plot_spectrum(results_list, os.path.join(out_dir, "singular_spectrum.png"))
        files.append("singular_spectrum.png")
    return files


def write_outputs(out_dir: str, results: dict, probe_runs: list, want_latents: bool) -> list:
    """results.json, tables.md and the PNG figures of one checkpoint; returns the file names."""
    os.makedirs(out_dir, exist_ok=True)
    paper = load_paper_results()
    write_json(os.path.join(out_dir, "results.json"), results)
    with open(os.path.join(out_dir, "tables.md"), "w") as f:
        f.write(tables_markdown([results], paper))
    files = ["results.json", "tables.md"] + _plot_figures(out_dir, [results])
    for enc in ("teacher", "student"):
        if probe_runs and probe_runs[0][enc] is not None:
            name = f"pca_{enc}.png"
            plot_pca(probe_runs[0], enc, os.path.join(out_dir, name),
                     f"{'Teacher' if enc == 'teacher' else 'Student'} encoder, {_name(results)} (run 1, "
                     f"{len(probe_runs[0]['height'])} samples of {probe_runs[0]['num_robots']} robots)")
            files.append(name)
    if want_latents:
        save_latents(os.path.join(out_dir, "latents.npz"), probe_runs)
        files.append("latents.npz")
    return files


def check_same_robot(results_list: list) -> None:
    """--compare needs one robot: the first differing field is named."""
    ref = results_list[0]
    for other in results_list[1:]:
        for key in ref["robot"]:
            if key == "robot_sha1" and None in (ref["robot"][key], other["robot"].get(key)):
                continue                                 # an older checkpoint: nothing to compare
            if ref["robot"][key] != other["robot"].get(key):
                raise EvalError(f"--compare needs checkpoints of the same robot: '{key}' differs between "
                                f"{ref['checkpoint']} and {other['checkpoint']}")


def distinct_labels(results_list: list) -> list:
    """Copies of the results whose method labels are unique: where checkpoints share one (same variant),
    each gets its place in the list (as the --compare subfolders), run folder and iteration appended,
    e.g. 'Ours [0: dynawm-boxes @ 816]'."""
    labels = [r["method_label"] for r in results_list]
    out = []
    for i, r in enumerate(results_list):
        r = dict(r)
        if labels.count(r["method_label"]) > 1:
            folder, name = os.path.split(os.path.abspath(r["checkpoint"]))
            # train.py writes <run>/checkpoints/{last,ckpt_NNNNNN}.pt: name the run; otherwise the file
            generic = os.path.basename(folder) == "checkpoints" and (name == "last.pt" or name.startswith("ckpt_"))
            run = os.path.basename(os.path.dirname(folder)) if generic else os.path.splitext(name)[0]
            r["method_label"] += f" [{i}: {run} @ {r['iteration']}]"
        out.append(r)
    return out


def write_compare(out_dir: str, results_list: list) -> list:
    """Combined tables (one row per method, paper reference columns) and comparison figures."""
    check_same_robot(results_list)
    results_list = distinct_labels(results_list)
    os.makedirs(out_dir, exist_ok=True)
    paper = load_paper_results()
    write_json(os.path.join(out_dir, "results.json"), {"format_version": RESULTS_FORMAT, "methods": results_list})
    with open(os.path.join(out_dir, "tables.md"), "w") as f:
        f.write(tables_markdown(results_list, paper))
    return ["results.json", "tables.md"] + _plot_figures(out_dir, results_list)
