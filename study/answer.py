"""The answer to a study: pass rates, percentiles, sensitivity, worst samples, a report.

From the stored rows (samples whose ``status`` is ``ok``):

* **pass rate** of each limit (``TEST.CTRL.limit:TEXT``), of each test and controller and of
  the whole sample (every limit of every test, no fault);
* **percentiles** (1, 5, 50, 95, 99), mean, min and max of every metric column;
* **sensitivity**: Spearman's rank correlation of every varied numeric parameter with every
  metric (pairs where both are finite; ``nan`` for a parameter that does not vary), so the
  parameter that moves a metric most is the one with the largest ``|rho|``;
* the **worst samples** of each limit (the most extreme value it checked, failing first), each
  written to ``OUT/worst/`` as a complete ``sim-obc --params`` file with the study's tests as a
  campaign beside it (``campaign.toml``), to reproduce it on the emulated bench:
  ``bench run OUT/worst/campaign.toml --lockstep --emulator-params OUT/worst/FILE.toml``;
* a report, ``OUT/report/index.html`` with PNG figures: histograms of every metric (limits
  drawn) and scatter plots of metrics against the parameters that move them most.

``OUT/answer.json`` holds the numbers.
"""

from __future__ import annotations

import html
import json
import math
import re
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from bench.campaign import Limit, limits_for
from sim_obc.params import ParamsError, params_to_dict
from study.run import metric_names, test_runs
from study.spec import Study
from study.store import ResultStore

__all__ = ["PERCENTILES", "Answer", "compute_answer", "spearman", "write_answer"]

PERCENTILES = (1, 5, 50, 95, 99)
WORST_PER_LIMIT = 3


def spearman(x: np.ndarray, y: np.ndarray) -> float:
    """Spearman's rank correlation of the finite pairs (ties ranked by their mean rank);
    ``nan`` for fewer than three pairs or a constant series."""
    from scipy.stats import rankdata

    keep = np.isfinite(x) & np.isfinite(y)
    if np.count_nonzero(keep) < 3:
        return math.nan
    rx = rankdata(x[keep])
    ry = rankdata(y[keep])
    sx, sy = float(np.std(rx)), float(np.std(ry))
    if sx == 0.0 or sy == 0.0:
        return math.nan
    return float(np.mean((rx - rx.mean()) * (ry - ry.mean())) / (sx * sy))


@dataclass(frozen=True)
class LimitRate:
    column: str
    test: str
    controller: str
    limit: str
    passed: int
    checked: int
    worst_samples: tuple[int, ...]

    @property
    def rate(self) -> float:
        return self.passed / self.checked if self.checked else math.nan


@dataclass(frozen=True)
class Answer:
    """The figures of a study (see the module docstring)."""

    samples_total: int
    samples_ok: int
    samples_failed: int
    samples_missing: int
    passed: int
    limits: tuple[LimitRate, ...]
    tests: dict[str, tuple[int, int]]  # TEST.CTRL -> (passed, checked)
    percentiles: dict[str, dict[str, float]]
    sensitivity: dict[str, dict[str, float]]  # metric -> parameter -> rho
    failures: dict[str, int]  # error text (first line) -> count

    def to_dict(self) -> dict[str, Any]:
        def clean(value: Any) -> Any:
            if isinstance(value, float):
                return value if math.isfinite(value) else None
            if isinstance(value, dict):
                return {k: clean(v) for k, v in value.items()}
            if isinstance(value, list | tuple):
                return [clean(v) for v in value]
            return value

        return clean(
            {
                "samples_total": self.samples_total,
                "samples_ok": self.samples_ok,
                "samples_failed": self.samples_failed,
                "samples_missing": self.samples_missing,
                "pass_rate": self.passed / self.samples_ok if self.samples_ok else math.nan,
                "limits": [
                    {
                        "test": r.test,
                        "controller": r.controller,
                        "limit": r.limit,
                        "pass_rate": r.rate,
                        "passed": r.passed,
                        "checked": r.checked,
                        "worst_samples": list(r.worst_samples),
                    }
                    for r in self.limits
                ],
                "tests": {
                    k: {"passed": p, "checked": n, "pass_rate": p / n if n else math.nan}
                    for k, (p, n) in self.tests.items()
                },
                "percentiles": self.percentiles,
                "sensitivity_spearman": self.sensitivity,
                "failures": self.failures,
            }
        )


def _limits(study: Study) -> list[tuple[str, str, Limit]]:
    out = []
    for spec, controller in test_runs(study):
        limits = limits_for(spec.limits, controller) if spec.kind == "sweep" else spec.limits
        out += [(spec.name, controller, limit) for limit in limits]
    return out


def metric_columns(study: Study) -> list[str]:
    return [
        f"{spec.name}.{controller}.{m}"
        for spec, controller in test_runs(study)
        for m in metric_names(spec.kind)
    ]


def numeric_params(study: Study) -> list[str]:
    return [f"param:{d.key}" for d in study.distributions if d.kind in ("float", "int")]


def compute_answer(study: Study, table: dict[str, np.ndarray]) -> Answer:
    """The answer from the stored columns (:meth:`ResultStore.table`)."""
    ok = table["status"] == "ok"
    n_ok = int(np.count_nonzero(ok))
    rates = []
    for test, controller, limit in _limits(study):
        column = f"{test}.{controller}.limit:{limit.text}"
        worst_col = f"{test}.{controller}.worst:{limit.text}"
        verdict = table[column][ok]
        values = table[worst_col][ok]
        samples = table["sample"][ok]
        # failing first, then the most extreme value in the failing direction
        sign = 1.0 if limit.op in ("<", "<=") else -1.0
        key = np.where(np.isfinite(values), -sign * values, -np.inf)
        order = np.lexsort((key, verdict))
        rates.append(
            LimitRate(
                column,
                test,
                controller,
                limit.text,
                int(np.count_nonzero(verdict)),
                int(verdict.size),
                tuple(int(s) for s in samples[order][:WORST_PER_LIMIT]),
            )
        )
    tests = {}
    for spec, controller in test_runs(study):
        column = f"{spec.name}.{controller}.passed"
        tests[f"{spec.name}.{controller}"] = (int(np.count_nonzero(table[column][ok])), n_ok)
    percentiles: dict[str, dict[str, float]] = {}
    sensitivity: dict[str, dict[str, float]] = {}
    params = numeric_params(study)
    for column in metric_columns(study):
        values = table[column][ok]
        finite = values[np.isfinite(values)]
        stats: dict[str, float] = {"n": float(finite.size)}
        if finite.size:
            for q, v in zip(PERCENTILES, np.percentile(finite, PERCENTILES), strict=True):
                stats[f"p{q}"] = float(v)
            stats.update(
                mean=float(finite.mean()), min=float(finite.min()), max=float(finite.max())
            )
        else:
            stats.update({f"p{q}": math.nan for q in PERCENTILES})
            stats.update(mean=math.nan, min=math.nan, max=math.nan)
        percentiles[column] = stats
        sensitivity[column] = {
            name[len("param:") :]: spearman(table[name][ok].astype(float), values)
            for name in params
        }
    failures: dict[str, int] = {}
    for error in table["error"][~ok]:
        first = str(error).splitlines()[0] if error else "(no message)"
        failures[first] = failures.get(first, 0) + 1
    return Answer(
        samples_total=study.samples,
        samples_ok=n_ok,
        samples_failed=int(np.count_nonzero(~ok)),
        samples_missing=study.samples - int(table["sample"].size),
        passed=int(np.count_nonzero(table["passed"][ok])),
        limits=tuple(rates),
        tests=tests,
        percentiles=percentiles,
        sensitivity=sensitivity,
        failures=failures,
    )


# --------------------------------------------------------------------------- TOML writing


def _toml_value(value: Any) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, int):
        return str(value)
    if isinstance(value, float):
        if math.isnan(value):
            return "nan"
        if math.isinf(value):
            return "inf" if value > 0 else "-inf"
        return repr(value)
    if isinstance(value, str):
        return json.dumps(value)  # a TOML basic string is a JSON string
    if isinstance(value, list | tuple):
        return "[" + ", ".join(_toml_value(v) for v in value) + "]"
    raise TypeError(f"cannot write {value!r} to TOML")


def params_toml(params_dict: dict[str, Any], header: Sequence[str]) -> str:
    """A complete sim-obc parameter file (``load_params`` reads it back to the same Params)."""
    lines = [f"# {line}" for line in header]
    lines.append(f"seed = {_toml_value(params_dict['seed'])}")
    for section, values in params_dict.items():
        if section == "seed":
            continue
        lines.append("")
        lines.append(f"[{section}]")
        lines += [f"{key} = {_toml_value(value)}" for key, value in values.items()]
    return "\n".join(lines) + "\n"


def campaign_toml(study: Study) -> str:
    """The study's tests as a campaign file (``bench run``)."""
    lines = [
        f"# The tests of study {study.name!r} ({study.path}), to run on one sample:",
        "#   bench run campaign.toml --lockstep --emulator-params SAMPLE.toml",
        f"name = {_toml_value(study.name)}",
        f"description = {_toml_value(study.description or 'tests of a tolerance study')}",
    ]
    for table in study.test_tables:
        lines += ["", "[[test]]"]
        lines += [f"{key} = {_toml_value(value)}" for key, value in table.items()]
    return "\n".join(lines) + "\n"


def _slug(text: str) -> str:
    return re.sub(r"[^A-Za-z0-9]+", "_", text).strip("_")[:80]


def write_worst(study: Study, answer: Answer, out_dir: Path) -> list[Path]:
    """Each limit's worst samples as sim-obc --params files (and the campaign beside them)."""
    worst_dir = out_dir / "worst"
    worst_dir.mkdir(parents=True, exist_ok=True)
    (worst_dir / "campaign.toml").write_text(campaign_toml(study))
    written: list[Path] = []
    for rate in answer.limits:
        for rank, sample in enumerate(rate.worst_samples, start=1):
            try:
                params = study.sample_params(sample)
            except ParamsError:
                continue
            what = _slug(f"{rate.test}.{rate.controller}.{rate.limit}")
            name = f"{what}-{rank}-sample{sample}"
            path = worst_dir / f"{name}.toml"
            header = [
                f"sample {sample} of study {study.name!r} ({study.path}):",
                f"worst #{rank} for {rate.test} {rate.controller}: {rate.limit}",
                "reproduce: bench run campaign.toml --lockstep --emulator-params THIS_FILE",
                "       or: sim-obc --pty --lockstep --params THIS_FILE",
            ]
            path.write_text(params_toml(params_to_dict(params), header))
            written.append(path)
    return written


# --------------------------------------------------------------------------- the report


def _figures(
    study: Study, table: dict[str, np.ndarray], answer: Answer, report: Path
) -> list[tuple[str, str]]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    ok = table["status"] == "ok"
    figures: list[tuple[str, str]] = []
    limits_by_metric: dict[str, list[Limit]] = {}
    for test, controller, limit in _limits(study):
        limits_by_metric.setdefault(f"{test}.{controller}.{limit.path}", []).append(limit)
    params = numeric_params(study)
    for spec, controller in test_runs(study):
        prefix = f"{spec.name}.{controller}"
        names = [f"{prefix}.{m}" for m in metric_names(spec.kind)]
        names = [n for n in names if np.any(np.isfinite(table[n][ok]))]
        if not names:
            continue
        cols = 4
        rows = math.ceil(len(names) / cols)
        fig, axes = plt.subplots(rows, cols, figsize=(4 * cols, 2.8 * rows), squeeze=False)
        for ax, name in zip(axes.flat, names, strict=False):
            values = table[name][ok]
            values = values[np.isfinite(values)]
            ax.hist(values, bins=min(40, max(5, int(math.sqrt(values.size)))), color="#4878a8")
            for limit in limits_by_metric.get(name, []):
                ax.axvline(limit.value, color="#c03030", linestyle="--", label=limit.text)
            ax.set_title(name[len(prefix) + 1 :], fontsize=9)
            ax.tick_params(labelsize=7)
        for ax in list(axes.flat)[len(names) :]:
            ax.axis("off")
        fig.suptitle(f"{prefix}: {int(np.count_nonzero(ok))} samples", fontsize=11)
        fig.tight_layout()
        file = f"hist_{_slug(prefix)}.png"
        fig.savefig(report / file, dpi=90)
        plt.close(fig)
        figures.append((f"Histograms, {prefix}", file))
        if not params:
            continue
        # scatter: the limited metrics and the most sensitive others, against every parameter
        limited = [n for n in names if n in limits_by_metric]
        ranked = sorted(
            (n for n in names if n not in limited),
            key=lambda n: (
                -max(
                    (abs(v) for v in answer.sensitivity[n].values() if math.isfinite(v)),
                    default=0.0,
                )
            ),
        )
        chosen = (limited + ranked)[:6]

        def strength(param: str, _chosen: list[str] = chosen) -> float:
            key = param[len("param:") :]
            rhos = [abs(answer.sensitivity[n][key]) for n in _chosen]
            return max((r for r in rhos if math.isfinite(r)), default=0.0)

        shown = sorted(params, key=lambda p: -strength(p))[:8]  # the parameters that move them
        fig, axes = plt.subplots(
            len(chosen), len(shown), figsize=(3 * len(shown), 2.5 * len(chosen)), squeeze=False
        )
        passed = table[f"{prefix}.passed"][ok]
        for r, name in enumerate(chosen):
            for c, param in enumerate(shown):
                ax = axes[r][c]
                x = table[param][ok].astype(float)
                y = table[name][ok]
                ax.scatter(x[passed], y[passed], s=6, color="#4878a8", label="passed")
                ax.scatter(x[~passed], y[~passed], s=6, color="#c03030", label="failed")
                rho = answer.sensitivity[name][param[len("param:") :]]
                ax.set_title(f"rho {rho:+.2f}" if math.isfinite(rho) else "rho -", fontsize=8)
                if c == 0:
                    ax.set_ylabel(name[len(prefix) + 1 :], fontsize=8)
                if r == len(chosen) - 1:
                    ax.set_xlabel(param[len("param:") :], fontsize=8)
                ax.tick_params(labelsize=6)
        fig.suptitle(f"{prefix}: metrics against parameters (red: test failed)", fontsize=11)
        fig.tight_layout()
        file = f"scatter_{_slug(prefix)}.png"
        fig.savefig(report / file, dpi=90)
        plt.close(fig)
        figures.append((f"Metrics against parameters, {prefix}", file))
    return figures


def _fmt(value: float) -> str:
    return "-" if not math.isfinite(value) else f"{value:.4g}"


def write_report(study: Study, table: dict[str, np.ndarray], answer: Answer, out_dir: Path) -> Path:
    """``OUT/report/index.html`` with its PNG figures."""
    report = out_dir / "report"
    report.mkdir(parents=True, exist_ok=True)
    figures = _figures(study, table, answer, report)
    e = html.escape
    parts = [
        "<!doctype html><html><head><meta charset='utf-8'>",
        f"<title>Study {e(study.name)}</title>",
        "<style>body{font-family:sans-serif;margin:2em}table{border-collapse:collapse}"
        "td,th{border:1px solid #bbb;padding:2px 6px;font-size:13px}"
        "td.n{text-align:right}.bad{color:#b00}</style></head><body>",
        f"<h1>Study {e(study.name)}</h1><p>{e(study.description)}</p>",
        f"<p>{answer.samples_ok} samples simulated of {answer.samples_total} "
        f"({answer.samples_failed} failed, {answer.samples_missing} not run); "
        f"{answer.passed} passed every limit "
        f"({_fmt(100.0 * answer.passed / answer.samples_ok) if answer.samples_ok else '-'} %).</p>",
        "<h2>Pass rate per limit</h2><table><tr><th>test</th><th>controller</th><th>limit</th>"
        "<th>pass rate %</th><th>passed / checked</th><th>worst samples</th></tr>",
    ]
    for r in answer.limits:
        cls = " class='bad'" if r.passed < r.checked else ""
        parts.append(
            f"<tr><td>{e(r.test)}</td><td>{e(r.controller)}</td><td>{e(r.limit)}</td>"
            f"<td class='n'{cls}>{_fmt(100.0 * r.rate)}</td><td class='n'>{r.passed} / "
            f"{r.checked}</td><td>{', '.join(str(s) for s in r.worst_samples)}</td></tr>"
        )
    parts.append("</table><h2>Percentiles</h2><table><tr><th>metric</th><th>n</th>")
    parts += [f"<th>p{q}</th>" for q in PERCENTILES]
    parts.append("<th>mean</th><th>min</th><th>max</th></tr>")
    for name, stats in answer.percentiles.items():
        cells = "".join(
            f"<td class='n'>{_fmt(stats[k])}</td>"
            for k in (*(f"p{q}" for q in PERCENTILES), "mean", "min", "max")
        )
        parts.append(f"<tr><td>{e(name)}</td><td class='n'>{int(stats['n'])}</td>{cells}</tr>")
    parts.append("</table>")
    params = [p[len("param:") :] for p in numeric_params(study)]
    if params:
        parts.append("<h2>Sensitivity (Spearman rank correlation)</h2><table><tr><th>metric</th>")
        parts += [f"<th>{e(p)}</th>" for p in params]
        parts.append("</tr>")
        for name, row in answer.sensitivity.items():
            cells = "".join(f"<td class='n'>{_fmt(row[p])}</td>" for p in params)
            parts.append(f"<tr><td>{e(name)}</td>{cells}</tr>")
        parts.append("</table>")
    if answer.failures:
        parts.append("<h2>Failed samples</h2><table><tr><th>error</th><th>samples</th></tr>")
        parts += [
            f"<tr><td>{e(k)}</td><td class='n'>{v}</td></tr>" for k, v in answer.failures.items()
        ]
        parts.append("</table>")
    for title, file in figures:
        parts.append(f"<h2>{e(title)}</h2><img src='{e(file)}' style='max-width:100%'>")
    parts.append(
        "<h2>Reproducing a sample</h2><p><code>bench run worst/campaign.toml --lockstep "
        "--emulator-params worst/FILE.toml</code> (files in <code>worst/</code>, one per limit "
        "and rank).</p></body></html>"
    )
    path = report / "index.html"
    path.write_text("\n".join(parts))
    return path


def write_answer(study: Study, store: ResultStore) -> tuple[Answer, Path]:
    """Compute the answer from ``store`` and write answer.json, worst/ and report/."""
    table = store.table()
    answer = compute_answer(study, table)
    out = store.out_dir
    (out / "answer.json").write_text(json.dumps(answer.to_dict(), indent=2) + "\n")
    write_worst(study, answer, out)
    return answer, write_report(study, table, answer, out)


def summary_lines(answer: Answer) -> list[str]:
    """The answer in a few lines for the terminal."""
    lines = [
        f"samples: {answer.samples_ok} simulated, {answer.samples_failed} failed, "
        f"{answer.samples_missing} not run; {answer.passed} passed every limit"
    ]
    for r in answer.limits:
        lines.append(
            f"  {100.0 * r.rate:6.2f} %  {r.test} {r.controller}: {r.limit}  "
            f"(worst: sample {', '.join(str(s) for s in r.worst_samples)})"
        )
    return lines
