"""The loop experiment's figures: success and completion time per mode and delay (the paper's
Figures 11-12 and Table V), ASAP vs teleoperation t-tests, traffic against the RGB-D stream.

``summarise(results)`` turns trial records (``pipeline.loop.trial.TrialResult.to_dict``) into
``summary.json``'s ``results`` list, one entry per mode and delay:
``mode, delay_s, trials, success_rate, success_ci95, completion_time_s {mean, sd, n},
bytes_per_s {up, down}, traffic_ratio`` (+ Table V columns and recovery counts for ASAP).
``traffic_ratio`` is the mode's total bytes/s over the compressed RGB-D stream a remote
operator would need at 30 frames/s (JPEG-90 RGB + PNG depth, measured on the trials' frames).
``delay_cost`` pairs each delay's trials with the same seeds' trials at the smallest delay swept
(the same board and subject): what the delay added to the completion time, with a bootstrap
interval, and how many pairs kept within the issue's budget of delay + 2 s.
"""

from __future__ import annotations

import json
import math
from collections import defaultdict
from pathlib import Path

import numpy as np

from common.files import atomic_write_text
from common.stats import mean_ci95, pooled_percentile_ci95, unpaired_t_test, wilson_interval

STREAM_FPS = 30.0


def _mean_sd(xs) -> dict:
    xs = [float(x) for x in xs if x is not None]
    if not xs:
        return {"mean": None, "sd": None, "n": 0}
    return {"mean": float(np.mean(xs)), "sd": float(np.std(xs, ddof=1)) if len(xs) > 1 else 0.0, "n": len(xs)}


def _timed(r: dict) -> bool:
    """A trial whose completion time counts: a success that has one (a success always should;
    one without is left out of the times rather than breaking the summary)."""
    return bool(r["success"]) and r.get("completion_time_s") is not None


def summarise(results: list[dict]) -> dict:
    cells: dict = defaultdict(list)
    for r in results:
        cells[(r["mode"], float(r["delay_s"]))].append(r)
    frame_bytes = [r["rgbd_frame_bytes"] for r in results if r.get("rgbd_frame_bytes")]
    stream_bps = float(np.mean(frame_bytes)) * STREAM_FPS if frame_bytes else None
    entries = []
    for (mode, delay), rs in sorted(cells.items(), key=lambda kv: (kv[0][0], kv[0][1])):
        k = sum(bool(r["success"]) for r in rs)
        lo, hi = wilson_interval(k, len(rs))
        up = float(np.mean([r["bytes_per_s"][0] for r in rs]))
        down = float(np.mean([r["bytes_per_s"][1] for r in rs]))
        e = {"mode": mode, "delay_s": delay, "trials": len(rs), "success_rate": k / len(rs),
             "success_ci95": [lo, hi],
             "completion_time_s": _mean_sd([r["completion_time_s"] for r in rs if _timed(r)]),
             "bytes_per_s": {"up": up, "down": down},
             "traffic_ratio": (up + down) / stream_bps if stream_bps else None,
             "failures": _count(r["failure"] or "none" for r in rs if not r["success"]),
             "wall_s": float(sum(r["wall_s"] for r in rs)), "world_s": float(sum(r["world_s"] for r in rs))}
        if mode == "asap":
            d = [r["details"] for r in rs if r.get("details")]
            e["table_v"] = {c: _mean_sd([x["table_v"].get(c) for x in d if x.get("table_v")])["mean"]
                            for c in ("recognition_s", "robot_s", "user_s", "wait_s")}
            e["error_recoveries"] = int(sum(x.get("error_recoveries", 0) for x in d))
            e["resyncs"] = int(sum(x.get("resyncs", 0) for x in d))
            sent = sum(x.get("named_object", 0) for x in d)
            e["wrong_object_rate"] = sum(x.get("wrong_object", 0) for x in d) / sent if sent else None
            e["wrong_label_rate"] = (sum(x.get("wrong_label", 0) for x in d) / max(1, sum(x.get("surgemes_sent", 0)
                                                                                       for x in d)))
            err = [v for x in d for v in x.get("replica_error_mm", [])]
            e["replica_error_mm_p95"] = float(np.percentile(err, 95)) if err else None
            # each trial is its own world: resampled by world, not by ring (a world's rings share
            # its calibration and light)
            lo, hi = pooled_percentile_ci95([x.get("replica_error_mm", []) for x in d], resamples=2000)
            e["replica_error_mm_p95_ci95"] = [lo, hi] if err else None
        else:
            lags = [r["details"].get("observed_lag_s") for r in rs if r.get("details")]
            e["observed_lag_s"] = _mean_sd(lags)["mean"]
            e["homing"] = {m: int(sum(r["details"]["homing"].get(m, 0) for r in rs)) for m in ("continuous", "move_and_wait")}
        entries.append(e)
    tests = []
    for delay in sorted({d for _, d in cells}):
        a = [r["completion_time_s"] for r in cells.get(("asap", delay), []) if _timed(r)]
        t = [r["completion_time_s"] for r in cells.get(("teleop", delay), []) if _timed(r)]
        if a or t:
            test = unpaired_t_test(a, t)
            ma, mt = (np.mean(a) if a else math.nan), (np.mean(t) if t else math.nan)
            tests.append({"delay_s": delay, "asap_mean_s": _none(ma), "teleop_mean_s": _none(mt),
                          "asap_faster_by": _none(1 - ma / mt) if a and t else None, **test})
    return {"results": entries, "t_tests": tests, "delay_cost": delay_cost(cells),
            "teleop_vs_own_time": teleop_vs_own_time(cells),
            "rgbd_stream_bytes_per_s": stream_bps, "stream_fps": STREAM_FPS}


def _interval(ci) -> str:
    """`` (lo-hi)`` for a report cell, or nothing (a summary written before it had one)."""
    return f" ({ci[0]:.2f}-{ci[1]:.2f})" if ci and all(v is not None and math.isfinite(v) for v in ci) else ""


def teleop_vs_own_time(cells: dict) -> dict | None:
    """The teleoperation baseline's check against its person model: at the smallest delay both
    modes swept, each successful teleoperated trial's completion time over the same subject's
    own time on the same board (``details.operator_done_s`` of its ASAP trial: first motion to
    the end of its last movement in the replica, where nothing lags). ``ratio`` is the mean
    teleop time over the mean own time of the pairs; the issue's goal is within 20 % at 0 s."""
    delays = sorted({d for mo, d in cells if mo == "teleop"} & {d for mo, d in cells if mo == "asap"})
    if not delays:
        return None
    d = delays[0]
    own = {(r["seed"], r.get("subject")): (r.get("details") or {}).get("operator_done_s") for r in cells[("asap", d)]}
    pairs = [(r["completion_time_s"], own[(r["seed"], r.get("subject"))]) for r in cells[("teleop", d)]
             if _timed(r) and own.get((r["seed"], r.get("subject"))) is not None]
    if not pairs:
        return {"delay_s": d, "pairs": 0, "teleop_mean_s": None, "own_mean_s": None, "ratio": None}
    tele, mine = (float(np.mean([p[i] for p in pairs])) for i in (0, 1))
    return {"delay_s": d, "pairs": len(pairs), "teleop_mean_s": tele, "own_mean_s": mine, "ratio": tele / mine}


DELAY_BUDGET_S = 2.0    # the goal: a delay d costs at most d + 2 s of completion time


def delay_cost(cells: dict) -> list[dict]:
    """Per mode and delay above the smallest one swept (the reference): the completion time
    minus the reference's, paired by world seed and subject (both trials successful). ``mean_s``
    with its 95 % bootstrap interval ``ci95`` (with a handful of pairs the percentile interval
    is about their range), ``median_s``, ``pairs``, ``within_budget``: pairs whose cost is at
    most the reference-to-delay difference + 2 s. Trials with no partner, failed in either cell,
    or whose (seed, subject) appears twice in a cell (merged sweeps) are left out (``unpaired``)."""
    def key(r):
        return r["seed"], r.get("subject")

    def once(rs):
        counts: dict = defaultdict(int)
        for r in rs:
            counts[key(r)] += 1
        return {key(r): r for r in rs if counts[key(r)] == 1}

    out = []
    for mode in sorted({mo for mo, _ in cells}):
        delays = sorted(d for mo, d in cells if mo == mode)
        if len(delays) < 2:
            continue
        ref = {k: r["completion_time_s"] for k, r in once(cells[(mode, delays[0])]).items() if _timed(r)}
        for d in delays[1:]:
            rs = cells[(mode, d)]
            diffs = [r["completion_time_s"] - ref[k] for k, r in once(rs).items() if _timed(r) and k in ref]
            lo, hi = mean_ci95(diffs)
            budget = d - delays[0] + DELAY_BUDGET_S
            out.append({"mode": mode, "delay_s": d, "reference_delay_s": delays[0], "pairs": len(diffs),
                        "unpaired": len(rs) - len(diffs), "mean_s": _none(np.mean(diffs)) if diffs else None,
                        "median_s": _none(np.median(diffs)) if diffs else None, "ci95": [_none(lo), _none(hi)],
                        "budget_s": budget, "within_budget": int(sum(x <= budget for x in diffs))})
    return out


def _count(xs) -> dict:
    out: dict = {}
    for x in xs:
        out[x] = out.get(x, 0) + 1
    return out


def _none(x):
    return None if x is None or not np.isfinite(x) else float(x)


def plot(summary: dict, out: Path) -> list[Path]:
    """Figures 11 (success vs delay, 95 % intervals) and 12 (completion time vs delay) as PNGs."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    paths = []
    colours = {"asap": "#1f77b4", "teleop": "#d62728"}
    fig, ax = plt.subplots(figsize=(5.5, 3.6))
    for mode in ("asap", "teleop"):
        es = [e for e in summary["results"] if e["mode"] == mode]
        if not es:
            continue
        x = [e["delay_s"] for e in es]
        y = [e["success_rate"] for e in es]
        err = [[max(0.0, yy - e["success_ci95"][0]) for yy, e in zip(y, es)],
               [max(0.0, e["success_ci95"][1] - yy) for yy, e in zip(y, es)]]
        ax.errorbar(x, y, yerr=err, marker="o", capsize=3, label=mode, color=colours[mode])
    ax.set_xlabel("one-way delay (s)")
    ax.set_ylabel("task success (6 of 6 rings)")
    ax.set_ylim(-0.05, 1.05)
    ax.legend()
    ax.set_title("Success under delay (95 % Wilson intervals)")
    fig.tight_layout()
    paths.append(_save(fig, out / "fig11_success.png"))
    fig, ax = plt.subplots(figsize=(5.5, 3.6))
    for mode in ("asap", "teleop"):
        es = [e for e in summary["results"] if e["mode"] == mode and e["completion_time_s"]["n"]]
        if not es:
            continue
        ax.errorbar([e["delay_s"] for e in es], [e["completion_time_s"]["mean"] for e in es],
                    yerr=[e["completion_time_s"]["sd"] for e in es], marker="o", capsize=3, label=mode,
                    color=colours[mode])
    ax.set_xlabel("one-way delay (s)")
    ax.set_ylabel("completion time (s, successful trials)")
    if ax.lines:
        ax.legend()
    else:                   # no trial succeeded: say so rather than draw empty axes without a key
        ax.text(0.5, 0.5, "no successful trial", transform=ax.transAxes, ha="center", va="center")
    ax.set_title("Completion time under delay (mean +- sd)")
    fig.tight_layout()
    paths.append(_save(fig, out / "fig12_time.png"))
    plt.close("all")
    return paths


def _save(fig, path: Path) -> Path:
    tmp = path.with_name(f".{path.stem}.partial.png")
    fig.savefig(tmp, dpi=120)
    tmp.replace(path)
    return path


def report(summary: dict, meta: dict) -> str:
    """The markdown report: command, seeds, versions, the table, tests and traffic."""
    lines = ["# asap eval loop", "", f"Command: `{meta.get('command', '')}`", "",
             f"- seed {meta.get('seed')}, trials per cell {meta.get('trials')}, turbulence {meta.get('turbulence')}, "
             f"recogniser {meta.get('recogniser')}, perception {meta.get('perception')}",
             "- link: " + (f"live, two processes over real sockets through the relay at {meta['live_rate']:g} world s "
                           "per wall s (not deterministic)" if meta.get("live_rate") else
                           "simulated, one process on the virtual clock (deterministic)"),
             f"- versions: {json.dumps(meta.get('versions', {}))}"
             + (f"; code fingerprint {meta['code']}" if meta.get("code") else "")
             + (f"; merged from code fingerprints {', '.join(meta['codes'])}" if meta.get("codes") else ""),
             *([f"- wall time: {meta['sweep_wall_s'] / 60:.1f} min over {meta['runs']} run(s) of the command"]
               if meta.get("sweep_wall_s") is not None else []),
             f"- RGB-D stream (JPEG-90 + PNG depth at {summary['stream_fps']:.0f} frames/s): "
             f"{(summary['rgbd_stream_bytes_per_s'] or 0) / 1e6:.2f} MB/s", "",
             "| mode | delay s | trials | success (95 % CI) | completion s (mean +- sd, n) | up B/s | down B/s | "
             "traffic vs RGB-D | world s / wall s | failures |", "|---|---|---|---|---|---|---|---|---|---|"]
    for e in summary["results"]:
        c = e["completion_time_s"]
        ct = f"{c['mean']:.1f} +- {c['sd']:.1f} ({c['n']})" if c["n"] else "-"
        ratio = f"{100 * e['traffic_ratio']:.3f} %" if e["traffic_ratio"] is not None else "-"
        # the cell's world seconds over its wall seconds (each trial's pace, summed; the sweep's
        # other workers share the machine)
        rt = f"{e['world_s'] / e['wall_s']:.2f}x" if e.get("wall_s") else "-"
        lines.append(f"| {e['mode']} | {e['delay_s']:g} | {e['trials']} | {e['success_rate']:.2f} "
                     f"({e['success_ci95'][0]:.2f}-{e['success_ci95'][1]:.2f}) | {ct} | {e['bytes_per_s']['up']:.0f} | "
                     f"{e['bytes_per_s']['down']:.0f} | {ratio} | {rt} | {e['failures'] or ''} |")
    asap = [e for e in summary["results"] if e["mode"] == "asap"]
    if asap:
        lines += ["", "ASAP per delay (the paper's Table V columns, mean s per executed surgeme; recoveries):", "",
                  "| delay s | recognition | robot | user | wait | error recoveries | resyncs | wrong object | "
                  "wrong label | replica p95 mm (95 % bootstrap over worlds) |", "|---|---|---|---|---|---|---|---|---|---|"]
        for e in asap:
            tv = e["table_v"]
            f = lambda x: "-" if x is None else f"{x:.2f}"  # noqa: E731
            lines.append(f"| {e['delay_s']:g} | {f(tv['recognition_s'])} | {f(tv['robot_s'])} | {f(tv['user_s'])} | "
                         f"{f(tv['wait_s'])} | {e['error_recoveries']} | {e['resyncs']} | {f(e['wrong_object_rate'])} | "
                         f"{f(e['wrong_label_rate'])} | {f(e['replica_error_mm_p95'])}{_interval(e.get('replica_error_mm_p95_ci95'))} |")
    tele = [e for e in summary["results"] if e["mode"] == "teleop"]
    if tele:
        lines += ["", "Teleoperation: the lag the person observed and how it homed in (submovements):", "",
                  "| delay s | observed lag s | continuous | move-and-wait |", "|---|---|---|---|"]
        for e in tele:
            lag = "-" if e["observed_lag_s"] is None else f"{e['observed_lag_s']:.2f}"
            lines.append(f"| {e['delay_s']:g} | {lag} | {e['homing']['continuous']} | {e['homing']['move_and_wait']} |")
    if summary["t_tests"]:
        lines += ["", "Completion time, ASAP vs teleoperation (Welch's unpaired t-test, successful trials):", "",
                  "| delay s | ASAP mean s | teleop mean s | ASAP faster by | t | p |", "|---|---|---|---|---|---|"]
        for t in summary["t_tests"]:
            g = lambda x, fmt: "-" if x is None or (isinstance(x, float) and not math.isfinite(x)) else fmt.format(x)  # noqa: E731
            lines.append(f"| {t['delay_s']:g} | {g(t['asap_mean_s'], '{:.1f}')} | {g(t['teleop_mean_s'], '{:.1f}')} | "
                         f"{g(t['asap_faster_by'], '{:.0%}')} | {g(t['t'], '{:.2f}')} | {g(t['p'], '{:.3g}')} |")
    own = summary.get("teleop_vs_own_time")
    if own and own["pairs"]:
        lines += ["", f"Teleoperation at {own['delay_s']:g} s against the same subjects' own time on the same boards (their "
                  f"movements in the ASAP replica, where nothing lags): {own['teleop_mean_s']:.1f} s vs "
                  f"{own['own_mean_s']:.1f} s, {own['ratio'] - 1:+.0%} over {own['pairs']} pairs (goal at 0 s: within 20 %)."]
    if summary.get("delay_cost"):
        lines += ["", "What the delay costs, paired by seed with the smallest delay swept (both trials successful; "
                  f"budget: the extra delay + {DELAY_BUDGET_S:g} s):", "",
                  "| mode | delay s | vs delay s | pairs | mean s (95 % bootstrap) | median s | within budget |",
                  "|---|---|---|---|---|---|---|"]
        for c in summary["delay_cost"]:
            g = lambda x: "-" if x is None else f"{x:+.1f}"  # noqa: E731
            ci = "" if c["ci95"][0] is None else f" ({c['ci95'][0]:+.1f} to {c['ci95'][1]:+.1f})"
            lines.append(f"| {c['mode']} | {c['delay_s']:g} | {c['reference_delay_s']:g} | {c['pairs']} | "
                         f"{g(c['mean_s'])}{ci} | {g(c['median_s'])} | {c['within_budget']} of {c['pairs']} "
                         f"(<= {c['budget_s']:g} s) |")
    lines += ["", "Figures: `fig11_success.png`, `fig12_time.png`. Per-trial records: `trials.jsonl`."]
    return "\n".join(lines) + "\n"


def write_report(out: Path, summary: dict, meta: dict) -> None:
    plot(summary, out)
    atomic_write_text(out / "report.md", report(summary, meta))
