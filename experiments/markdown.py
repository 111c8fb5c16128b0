"""Markdown of the report: number formats, tables, the definitions, and paths that travel.

A report is committed and read elsewhere, so it names the experiment folder
relative to the repository (or to the report) and never as an absolute path
of the machine it was made on.
"""

from __future__ import annotations

import math
import os
from pathlib import Path
from typing import Sequence

from . import stats
from .paper import thresholds_text


def fmt(v: float | None, digits: int = 2) -> str:
    if v is None or not math.isfinite(v):
        return "n/a"
    return f"{v:,.{digits}f}"


def fmt_pct(v: float | None) -> str:
    return "n/a" if v is None else f"{v:.2f}%"


def md_table(header: Sequence[str], rows: Sequence[Sequence[str]]) -> str:
    out = ["| " + " | ".join(header) + " |", "|" + "|".join("---" for _ in header) + "|"]
    out += ["| " + " | ".join(str(c) for c in row) + " |" for row in rows]
    return "\n".join(out)


def mode_note(p: stats.Percentages) -> str:
    """Which case of the paper's percentage rule a table used."""
    if p.mode == "ratio":
        return "value / Baseline-sum (negative values: 0 %)"
    if p.mode == "shifted":
        return f"shifted by the most negative value ({p.shift:,.2f})"
    return "undefined (no Baseline-sum, or Baseline-sum is the lowest after the shift)"


def repository_root(path: Path) -> Path | None:
    """The nearest folder at or above ``path`` that holds ``.git``."""
    for d in (path, *path.parents):
        if (d / ".git").exists():
            return d
    return None


def folder_text(folder: Path | str, out: Path | str) -> str:
    """The experiment folder as the report names it, and relative to what.

    Inside the repository that holds the report: relative to its root. With no
    repository: relative to the report's folder, unless the two share nothing
    but ``/``. Anywhere else only the folder's name, since a path of the
    machine that made the report means nothing to its readers.
    """
    folder, out = Path(folder).resolve(), Path(out).resolve()
    repo = repository_root(out)
    if repo is not None and folder.is_relative_to(repo):
        return f"`{folder.relative_to(repo).as_posix() or '.'}` (relative to the repository root)"
    if repo is None and os.path.commonpath([folder, out]) != folder.anchor:
        return f"`{Path(os.path.relpath(folder, out)).as_posix()}` (relative to this report's folder)"
    where = "outside the repository" if repo is not None else "on another branch of the file system"
    return f"`{folder.name}` ({where}; only its name is given)"


def definitions(end_fraction: float, reps: int) -> list[str]:
    """The report's definitions section: every number it states comes from ``stats`` or ``paper``."""
    f = end_fraction
    a = stats.RUNNING_ALPHA
    return [
        "## Definitions",
        "",
        "- **R̄** of a run: the mean over all its rounds of the round's `reward_mean` (the mean, over the workers, "
        "of each worker's mean episodic return of its latest rollout). The R̄ of a rule is the mean over its runs (seeds). "
        "Asynchronous runs (A3C, IMPALA: one round per push) count only the pushes that ended an episode (their "
        "`metrics.episodes` > 0; the reward of such a push is the mean return of the episodes it ended); the others "
        "repeat the previous reward and are left out of every statistic and curve.",
        f"- **R̄_end** of a run: the same mean over the last {f:.0%} of its rounds (ceil({f:g} n) rounds, at least one). "
        "The paper does not define the window of its \"average end reward\"; this is ours.",
        "- **% of Baseline-sum**, the paper's rule: \"when most algorithms have a negative reward, we shift all "
        "algorithms by the most negative value. However, if one or two algorithms get a negative reward, their percent "
        "is written as 0%.\" Here \"most\" = more than half of the rules in the table are negative; then "
        "% = 100 (v - m) / (b - m) with m the most negative value and b Baseline-sum, otherwise % = 100 v / b and 0 % "
        "for negative v. Our addition: a Baseline-sum <= 0 is always shifted; if Baseline-sum is then the lowest "
        "value, the percentages are n/a. Each table says which case applied. Intervals of the % (figure "
        "`bars_vs_sum.png`) are 95 % percentile intervals of the same rule applied to bootstrap means "
        f"(runs resampled within each rule, {reps} resamples).",
        f"- **Steps to threshold**: the running score s_t = {a:g} s_(t-1) + {1 - a:g} r_t over the `reward_mean` of the run's "
        "rollouts (s_0 = r_0; a rollout is a round whose cumulative `env_steps` grew: the K epochs x M minibatches "
        "rounds of one rollout repeat its reward and are counted once); a run's value is the cumulative `env_steps` "
        "(all workers) of the first rollout with s_t >= threshold. The table shows the median over runs, a run that never got there counting as infinite; when "
        "that median is infinite the median training length is shown with a '+'. (k/n) = runs that got there. "
        "% = 100 x Baseline-sum steps / rule steps (faster = above 100 %), 0.0 % for a rule that did not get there. "
        f"Thresholds are the paper's ({thresholds_text()}).",
        "- **Variance table**: at each round the standard deviation (ddof 1) of `reward_mean` across the runs, "
        "averaged over the rounds (up to the shortest run). The paper calls its table \"variance\" without a "
        "definition; its values are on the scale of a standard deviation, so this is one.",
        "- **IQM**: interquartile mean (25 % trimmed mean over all runs and environments) of a per-run score (R̄ or "
        "R̄_end), with 95 % stratified-bootstrap percentile intervals (runs resampled within each environment), "
        f"{reps} resamples, computed with rliable (`metrics.aggregate_iqm`, `library.get_interval_estimates`).",
        "- **P(X > Baseline-sum)**: probability that a run of X has a higher score than a run of Baseline-sum in the "
        "same environment (Mann-Whitney U / (n m), ties 1/2), averaged over environments, with the same kind of "
        "interval (rliable `metrics.probability_of_improvement`).",
        "- **Aggregating across environments**: scores are normalised per environment as (x - lo) / (hi - lo), "
        "lo and hi the lowest and highest score of any run of any rule in that environment (so 0 = worst run, "
        "1 = best run seen there), separately for R̄ and R̄_end. Only environments in which the rule (and, for "
        "P, Baseline-sum) has finished runs enter its row (column `envs`); to keep the run x environment matrix "
        "rectangular, each environment contributes the first n seeds, n the smallest number of runs the rule has in "
        "those environments. P(X > Y) does not depend on the normalisation.",
        "- **Curves**: the mean over runs of `reward_mean` against env steps (one point per rollout), each run "
        "linearly interpolated on a "
        "common grid (from the latest first point to the earliest last point of the runs), with the 95 % t interval "
        "of the mean (mean +- t(0.975, n-1) s / sqrt(n)).",
        "",
    ]
