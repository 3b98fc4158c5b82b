"""``report.html``: the analysis on one page (tables first, then figures), no external assets.

Figures are linked relative to the report (``figures/*.png``), so the directory can be moved
or served as it is.
"""

from __future__ import annotations

import html
import json
from pathlib import Path
from typing import Any

_CSS = """
body{font-family:system-ui,sans-serif;max-width:1200px;margin:1.5em auto;padding:0 1em;color:#222}
table{border-collapse:collapse;margin:0.6em 0 1.2em}
td,th{border:1px solid #ccc;padding:3px 7px;text-align:right;font-variant-numeric:tabular-nums}
th{background:#f2f2f2}td:first-child,th:first-child{text-align:left}
figure{display:inline-block;margin:0.4em;vertical-align:top}
figure img{max-width:100%;border:1px solid #ddd}figcaption{font-size:0.85em;color:#555}
.note{color:#555;font-size:0.9em}code{background:#f5f5f5;padding:0 3px}
"""


def _f(x: Any, spec: str = ".3f") -> str:
    if x is None:
        return "–"
    if isinstance(x, float):
        return format(x, spec)
    return html.escape(str(x))


def _pct(x: Any) -> str:
    return "–" if x is None else f"{100 * x:.0f}%"


def _table(head: list[str], rows: list[list[str]]) -> str:
    h = "".join(f"<th>{html.escape(c)}</th>" for c in head)
    body = "".join("<tr>" + "".join(f"<td>{c}</td>" for c in r) + "</tr>" for r in rows)
    return f"<table><tr>{h}</tr>{body}</table>"


def findings(doc: dict[str, Any]) -> list[str]:
    """Plain sentences per road from the numbers (what wheel-only estimation gets wrong)."""
    out = []
    for road, s in doc["roads"].items():
        rm = s.get("rmse")
        if not rm:
            continue
        raw = rm["raw"]
        parts = [
            f"<b>{html.escape(road)}</b>: without a filter vx is off by {_f(raw[0])} m/s RMS and "
            f"wz by {_f(raw[2])} rad/s RMS"
        ]
        drift = s.get("drift_m") or {}
        if drift.get("raw") is not None:
            parts.append(
                f"after the run dead reckoning is {_f(drift['raw'], '.2f')} m from the true position "
                f"(median; true path {_f(s.get('distance_m'), '.2f')} m)"
            )
        g = s.get("scale_to_truth") or {}
        if g.get("raw") and g.get("kf"):
            parts.append(
                f"true wz ≈ {_f(g['raw'][2], '.2f')} × the eq. 16 wz and "
                f"{_f(g['kf'][2], '.2f')} × the KF's (least squares)"
            )
        nees = s.get("nees") or {}
        for k in ("kf", "ukf"):
            o = (nees.get(k) or {}).get("obs_2dof")
            if o and o.get("inside") is not None:
                parts.append(
                    f"{k.upper()} NEES (vx, wz) inside its 95% band on {_pct(o['inside'])} of steps, "
                    f"above it (overconfident) on {_pct(o['above'])}"
                )
        if s.get("faulted_runs"):
            parts.append(
                f"{s['faulted_runs']} of {s['runs']} runs ended in a safety stop ("
                + ", ".join(f"{k} x{v}" for k, v in s.get("faults", {}).items())
                + ")"
            )
        d = s.get("ukf_vs_kf")
        if d:
            parts.append(
                "UKF minus KF: largest difference of means "
                + ", ".join(
                    f"{c} {_f(v, '.2g')}"
                    for c, v in zip(("vx", "vy", "wz"), d["max_abs_mean_diff"], strict=True)
                )
            )
        out.append("; ".join(parts) + ".")
    return out


def render(
    doc: dict[str, Any],
    figs: dict[str, list[tuple[str, str]]],
    campaign: dict[str, Any] | None = None,
) -> str:
    """The report page as an HTML string."""
    roads = doc["roads"]
    parts = [
        "<!doctype html><html><head><meta charset='utf-8'><title>robotd study</title>",
        f"<style>{_CSS}</style></head><body>",
        "<h1>robotd study: wheel-only body-velocity estimation</h1>",
    ]
    if campaign:
        a = campaign.get("args", {})
        ver = campaign.get("versions", {})
        parts.append(
            "<p class='note'>Simulated campaign: "
            f"roads {html.escape(', '.join(a.get('roads', [])))}, {a.get('runs')} runs per road of "
            f"{a.get('duration_s')} s, campaign seed {a.get('seed')}; command "
            f"<code>{html.escape(campaign.get('command', ''))}</code>; "
            f"{_f(campaign.get('elapsed_s'), '.1f')} s for the runs on {campaign.get('jobs')} processes; "
            f"robotd {html.escape(str(ver.get('robotd')))} at git {html.escape(str(ver.get('git')))}"
            + (" with uncommitted changes" if ver.get("git_dirty") else "")
            + ".</p>"
        )
    parts.append(
        f"<p class='note'>{doc.get('inputs', '?')} runs analysed; total {_f(doc.get('elapsed_s'), '.1f')} s. "
        "raw = eq. 16 applied to the measured wheel speeds (no filter). NEES uses the full state "
        "(3 dof) and the observable subspace vx, wz (2 dof; vy does not enter the wheel speeds, so "
        "its variance only grows by Q each step); a consistent filter has 95% of steps inside "
        "the band.</p>"
    )
    fnd = findings(doc)
    if fnd:
        parts.append("<h2>Findings against ground truth</h2><ul>")
        parts += [f"<li>{s}</li>" for s in fnd]
        parts.append("</ul>")

    parts.append("<h2>Wheels: ANOVA and medians</h2>")
    wheels = next(iter(roads.values()))["wheels"]
    rows = []
    for road, s in roads.items():
        a = s["anova"]
        pr = a.get("per_run", {})
        rows.append(
            [
                html.escape(road),
                str(s["runs"]),
                _f(a["F"], ".4g"),
                _f(a["p"], ".3g"),
                _f(pr.get("F_median"), ".3g"),
                _pct(pr.get("p_lt_0.05")),
            ]
            + [_f(s["medians"].get(w)) for w in wheels]
        )
    parts.append(
        _table(
            ["road", "runs", "F (pooled)", "p", "F median per run", "runs p<0.05"]
            + [f"median {w} (rad/s)" for w in wheels],
            rows,
        )
    )

    if any(s.get("rmse") for s in roads.values()):
        parts.append("<h2>Against ground truth: RMSE [vx m/s, vy m/s, wz rad/s]</h2>")
        rows = []
        for road, s in roads.items():
            rm = s.get("rmse")
            if not rm:
                continue
            drift = s.get("drift_m") or {}
            rows.append(
                [html.escape(road)]
                + [" / ".join(_f(v) for v in rm.get(k, [None] * 3)) for k in ("raw", "kf", "ukf")]
                + [_f(drift.get(k), ".2f") for k in ("raw", "kf", "ukf", "truth")]
            )
        parts.append(
            _table(
                [
                    "road",
                    "raw",
                    "KF",
                    "UKF",
                    "drift raw (m)",
                    "drift KF",
                    "drift UKF",
                    "drift truth-integrated",
                ],
                rows,
            )
        )
        parts.append("<h2>Is the covariance honest? NEES and NIS</h2>")
        rows = []
        for road, s in roads.items():
            ne = s.get("nees") or {}
            nis = s.get("nis") or {}
            if not ne:
                continue
            row = [html.escape(road)]
            for k in ("kf", "ukf"):
                f3 = (ne.get(k) or {}).get("full_3dof", {})
                o2 = (ne.get(k) or {}).get("obs_2dof", {})
                ni = nis.get(k, {})
                row += [
                    _pct(f3.get("inside")),
                    _pct(o2.get("inside")),
                    _pct(o2.get("above")),
                    _f(o2.get("mean"), ".3g"),
                    _f(ni.get("mean"), ".3g"),
                    _pct(ni.get("inside")),
                ]
            rows.append(row)
        head = ["road"]
        for k in ("KF", "UKF"):
            head += [
                f"{k} NEES3 in 95%",
                f"{k} NEES2 in 95%",
                f"{k} NEES2 above",
                f"{k} mean NEES2",
                f"{k} mean NIS",
                f"{k} NIS in 95%",
            ]
        parts.append(_table(head, rows))

    parts.append("<h2>Log-likelihood per step</h2>")
    rows = []
    for road, s in roads.items():
        for k, ll in (s.get("loglik") or {}).items():
            rows.append(
                [
                    html.escape(road),
                    k.upper(),
                    _f(ll.get("mean"), ".3g"),
                    _f(ll.get("mean_first_1s"), ".3g"),
                    _f(ll.get("mean_last_1s"), ".3g"),
                    _f(ll.get("slope_per_s"), ".3g"),
                    _f(ll.get("std_over_steps"), ".3g"),
                ]
            )
    parts.append(
        _table(["road", "filter", "mean", "first 1 s", "last 1 s", "slope (1/s)", "std"], rows)
    )

    for section, items in figs.items():
        if not items:
            continue
        parts.append(f"<h2>Figures: {html.escape(section)}</h2>")
        for src, cap in items:
            parts.append(
                f"<figure><a href='{html.escape(src)}'><img src='{html.escape(src)}' "
                f"alt='{html.escape(cap)}'></a><figcaption>{html.escape(cap)}</figcaption></figure>"
            )
    parts.append("<h2>summary.json</h2><details><summary>show</summary><pre>")
    parts.append(html.escape(json.dumps(doc, indent=1)))
    parts.append("</pre></details></body></html>")
    return "\n".join(parts)


def write_report(
    path: Path,
    doc: dict[str, Any],
    figs: dict[str, list[tuple[str, str]]],
    campaign: dict[str, Any] | None = None,
) -> Path:
    """Write `render(...)` to `path` (UTF-8)."""
    path.write_text(render(doc, figs, campaign), encoding="utf-8")
    return path
