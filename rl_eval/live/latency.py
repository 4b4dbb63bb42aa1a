"""Per-instruction latency: where each millisecond between "the coach stopped talking" and "the
agent did it" went, and the p50/p95 summary report.

An instruction's :class:`~rl_eval.commands.TimedInstruction` carries ``time.monotonic()`` stamps
set along the live path. Stages are the differences of consecutive stamps:

====================  ===========================  =========================================
stage                 from -> to                   what takes the time
====================  ===========================  =========================================
``endpoint``          speech_end -> utterance_closed  the trailing silence the VAD waits for
``stt``               utterance_closed -> transcript_ready  speech-to-text
``classify``          transcript_ready -> classified  the interpreter (BERT + MLP, ONNX)
``apply``             classified -> applied          waiting for the env's next step
``total``             speech_end -> applied          what the issue's target (p95 <= 500 ms) bounds
``stt_compute``       stt_start -> stt_end           the engine's own time (not in the chain)
====================  ===========================  =========================================

``stt`` is the time the instruction *waited* for its transcript after the endpointer closed it.
Speech-to-text starts speculatively 100 ms into the trailing silence, so most of its compute
(``stt_compute``) overlaps the ``endpoint`` wait and ``stt`` is often 0.
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Iterable, Sequence

import numpy as np

from nli_taxonomy.atomic import atomic_path, atomic_write_json, atomic_write_text

STAGES: tuple[tuple[str, str, str], ...] = (
    ("endpoint", "speech_end", "utterance_closed"),
    ("stt", "utterance_closed", "transcript_ready"),
    ("classify", "transcript_ready", "classified"),
    ("apply", "classified", "applied"),
    ("total", "speech_end", "applied"),
    ("stt_compute", "stt_start", "stt_end"),
)
STAGE_NAMES = tuple(s[0] for s in STAGES)
TARGET_P95_MS = 500.0
"""Issue 6: end of utterance to command applied, p95, endpointing included."""


def stage_ms(stamps: dict[str, float]) -> dict[str, float]:
    """The stages (ms) that both of whose stamps are present."""
    out = {}
    for name, a, b in STAGES:
        if a in stamps and b in stamps:
            out[name] = (stamps[b] - stamps[a]) * 1000.0
    return out


def latency_s(stamps: dict[str, float], until: str = "applied") -> float | None:
    """Speech end to ``until`` in seconds (the ``lat`` of the paper's ``g = lat * fps``)."""
    if "speech_end" not in stamps or until not in stamps:
        return None
    return max(stamps[until] - stamps["speech_end"], 0.0)


@dataclass(frozen=True)
class StageSummary:
    n: int
    p50_ms: float
    p95_ms: float
    mean_ms: float
    max_ms: float

    def to_dict(self) -> dict:
        return {k: (round(v, 2) if isinstance(v, float) else v) for k, v in self.__dict__.items()}


def summarize(records: Iterable[dict[str, float]]) -> dict[str, StageSummary]:
    """p50/p95/mean/max of each stage over the records (``stage -> ms`` dicts)."""
    recs = list(records)
    out = {}
    for name in STAGE_NAMES:
        vals = np.array([r[name] for r in recs if name in r and math.isfinite(r[name])], dtype=np.float64)
        if vals.size:
            out[name] = StageSummary(
                int(vals.size),
                float(np.percentile(vals, 50)),
                float(np.percentile(vals, 95)),
                float(vals.mean()),
                float(vals.max()),
            )
    return out


def plot_latency(rows: Sequence[dict], path: Path, title: str = "Live latency per instruction") -> Path:
    """Stacked bars (endpoint / stt / classify / apply) per instruction, with the 500 ms target."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = [r for r in rows if "total" in r.get("stages_ms", {})]
    fig, (ax, ax2) = plt.subplots(1, 2, figsize=(11, 4), gridspec_kw={"width_ratios": [3, 1]})
    colors = {"endpoint": "#8da0cb", "stt": "#fc8d62", "classify": "#66c2a5", "apply": "#e78ac3"}  # the chain
    x = np.arange(len(rows))
    bottom = np.zeros(len(rows))
    for st, c in colors.items():
        vals = np.array([r["stages_ms"].get(st, 0.0) for r in rows])
        ax.bar(x, vals, bottom=bottom, color=c, label=st)
        bottom += vals
    ax.axhline(TARGET_P95_MS, color="k", ls="--", lw=1, label=f"target p95 {TARGET_P95_MS:.0f} ms")
    ax.set_xlabel("instruction #")
    ax.set_ylabel("ms after speech end")
    ax.set_title(title)
    ax.legend(fontsize=8, loc="upper right")
    data = [[r["stages_ms"][st] for r in rows if st in r["stages_ms"]] for st in STAGE_NAMES]
    if any(data):
        ax2.boxplot([d if d else [0.0] for d in data], showfliers=True)
        ax2.set_xticks(range(1, len(STAGE_NAMES) + 1), list(STAGE_NAMES))
    ax2.set_title("per stage (ms)")
    ax2.tick_params(axis="x", rotation=45)
    fig.tight_layout()
    with atomic_path(path) as tmp:
        fig.savefig(tmp, dpi=110)
    plt.close(fig)
    return path


def write_report(
    out_dir: str | os.PathLike,
    rows: Sequence[dict],
    *,
    meta: dict | None = None,
    failures: Sequence[str] = (),
    name: str = "latency",
) -> dict[str, Path]:
    """Write ``<name>.json``, ``<name>.md`` and ``<name>.png`` into ``out_dir``.

    ``rows`` are the live log's instruction records (``text``, ``subtype``, ``command``, ``source``,
    ``applied_step``, ``stages_ms``, ...). Returns the paths written.
    """
    out = Path(out_dir)
    summary = summarize(r.get("stages_ms", {}) for r in rows if r.get("applied_step") is not None)
    total = summary.get("total")
    doc = {
        "meta": meta or {},
        "target_p95_ms": TARGET_P95_MS,
        "meets_target": bool(total and total.p95_ms <= TARGET_P95_MS),
        "summary": {k: v.to_dict() for k, v in summary.items()},
        "failures": list(failures),
        "instructions": list(rows),
    }
    paths = {"json": out / f"{name}.json", "md": out / f"{name}.md", "png": out / f"{name}.png"}
    atomic_write_json(paths["json"], doc, default=str)
    plot_latency(rows, paths["png"])
    lines = ["# Live coaching latency", ""]
    for k, v in (meta or {}).items():
        lines.append(f"- **{k}**: {v}")
    lines += [
        "",
        f"Instructions applied: {sum(1 for r in rows if r.get('applied_step') is not None)} of {len(rows)} heard.",
        "",
    ]
    if total:
        verdict = "meets" if total.p95_ms <= TARGET_P95_MS else "MISSES"
        lines.append(
            f"End of speech to command applied: p50 **{total.p50_ms:.0f} ms**, p95 **{total.p95_ms:.0f} ms** "
            f"({verdict} the {TARGET_P95_MS:.0f} ms p95 target)."
        )
        lines.append("")
    lines += ["| stage | n | p50 ms | p95 ms | mean ms | max ms |", "|---|---:|---:|---:|---:|---:|"]
    for k, v in summary.items():
        lines.append(f"| {k} | {v.n} | {v.p50_ms:.1f} | {v.p95_ms:.1f} | {v.mean_ms:.1f} | {v.max_ms:.1f} |")
    lines += [
        "",
        "`stt` is the wait for the transcript after the endpoint; speech-to-text starts 100 ms into the "
        "trailing silence (speculatively), so its compute (`stt_compute`) mostly hides in `endpoint`.",
        "",
        f"![latency]({paths['png'].name})",
        "",
    ]
    if failures:
        lines += ["## Failures reported", ""] + [f"- {f}" for f in failures] + [""]
    lines += [
        "## Instructions",
        "",
        "| # | heard | subtype | command | step | total ms |",
        "|---:|---|---|---|---:|---:|",
    ]
    for i, r in enumerate(rows):
        tot = r.get("stages_ms", {}).get("total")
        lines.append(
            f"| {i} | {r.get('text', '')} | {r.get('subtype') or ''} | {r.get('command', '')} | "
            f"{'' if r.get('applied_step') is None else r['applied_step']} | "
            f"{'' if tot is None else f'{tot:.0f}'} |"
        )
    atomic_write_text(paths["md"], "\n".join(lines) + "\n")
    return paths
