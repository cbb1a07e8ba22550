"""Read the sweep's records into benchmarks/RESULTS.md and its figures: benchmarks/sweep.py runs
the grid, this file reads it.

Per row (one head, env and budget, all seeds together): the mean and spread over seeds. Per
comparison of two rows of one task: the difference of their means with Welch's t, the exact
permutation p and a bootstrap interval (scipy.stats). Across the tasks of one script and budget:
the probability that a head improves on the gaussian and the interquartile mean of its scores
normalized by the gaussian's, with stratified bootstrap intervals (rliable: Agarwal et al. 2021,
"Deep Reinforcement Learning at the Edge of the Statistical Precipice"), the field's answer to
3 seeds a side, which cannot give a per-task p below 0.100.

The statistics and figures need requirements-bench.txt (scipy, rliable, matplotlib); without it
RESULTS.md gets the tables alone and says so (running the grid needs requirements.txt only).

Usage:
    python benchmarks/results.py    # rewrite RESULTS.md and the figures from benchmarks/records/
"""

from __future__ import annotations

import json

import numpy as np
import sweep  # benchmarks/sweep.py: a script's folder is first on sys.path, so this finds it beside this file

try:  # requirements-bench.txt
    import matplotlib
    import matplotlib.pyplot as plt
    from rliable import library, metrics, plot_utils
    from scipy import stats
except ImportError as error:
    MISSING = error.name  # the tables alone
else:
    MISSING = None
    matplotlib.use("Agg")  # figures only go to files: no window, no display needed

# the rows a group is read against, as (row, against) labels compared per env and budget; a
# group's comparison table and figures take them from whichever group of the grid ran them
BASELINE_PAIRS = (("gaussian", "gaussian (library PPO)"), ("gaussian, library value loss", "gaussian (library PPO)"),
                  ("gaussian, library value loss", "gaussian"))  # fmt: skip
FLOOR_ROW = next(cell.label for cell in sweep.grid() if cell.group == "gaussian-floor")  # "gaussian, min std .."
COMPARISONS = {
    "baseline-hopper": BASELINE_PAIRS,
    "baseline-more": BASELINE_PAIRS,
    # discretization alone, then the Poisson shape with its tied width, then both
    "discrete-gaussian": (
        ("discrete-gaussian", "gaussian"),
        ("unimodal (poisson)", "discrete-gaussian"),
        ("unimodal (poisson)", "gaussian"),
    ),
    # a gaussian whose width cannot collapse against the gaussian, unimodal and the discretized gaussian
    "gaussian-floor": ((FLOOR_ROW, "gaussian"), ("unimodal (poisson)", FLOOR_ROW), (FLOOR_ROW, "discrete-gaussian")),
    # ACKTR: each K against the gaussian, then the largest K against the smallest (the paper's
    # figure plots K = 9, 11, 15; its text states no order among them)
    "acktr-paper": (
        *((f"unimodal (poisson){k}", "gaussian") for k in (", K 9", "", ", K 15")),
        ("unimodal (poisson), K 15", "unimodal (poisson), K 9"),
    ),
    # the headline under the paper's settings and its released script's, each against the gaussian
    # with the same settings and against the same head with this project's defaults
    **{
        group: (
            (f"unimodal (poisson), {name}", f"gaussian, {name}"),
            (f"gaussian, {name}", "gaussian"),
            (f"unimodal (poisson), {name}", "unimodal (poisson)"),
        )
        for group, name in (
            ("humanoid-10m-released", "lr 1e-4 constant"),
            ("humanoid-10m-paper", "lr 2e-5 constant gamma 0.98"),
        )
    },
}


# a budget read inside the longer runs of a group: with a constant learning rate a run's first 3M
# steps are what a 3M run with its settings would do, so its 10M rows are also read at 3M (on the
# paper's metric up to there) against the 3M rows of the grid
READ_INSIDE = {"humanoid-10m-released": 3_000_000, "humanoid-10m-paper": 3_000_000}


def read_inside(record: dict, steps: int) -> dict | None:
    """A record as if its run had ended at `steps`: the last 20 evaluations at or before it (None
    where the record keeps fewer), and no final return."""
    evaluations = [value for step, value in record.get("evaluations", []) if step <= steps]
    return {"final_eval_mean": None, "last_evaluations": evaluations[-20:]} if len(evaluations) >= 20 else None


def load_records() -> list[dict]:
    """The records of the sweep's runs: the JSON files of records/ itself (its sub-folders, such as
    replays/ or earlier-code/, hold other records)."""
    return [json.loads(path.read_text()) for path in sorted(sweep.RECORDS.glob("*.json"))]


def last_evaluations_mean(record: dict) -> float | None:
    """The paper's metric for one run: the mean of its last 20 evaluations (the periodic ones of 5
    episodes, then the final one of 10). Records written before they kept these values have only a
    curve binned to 100 points, which holds them as logged when the run had fewer evaluations."""
    curve = record.get("eval_return", [])
    values = record.get("last_evaluations") or ([value for _, value in curve[-20:]] if len(curve) < 100 else [])
    return float(np.mean(values)) if values else None


# what the comparisons and aggregates read of a record (None where it does not keep it)
METRICS = {"final return": lambda record: record["final_eval_mean"], "last 20 evaluations": last_evaluations_mean}


def difference_of_means(a: list[float], b: list[float]) -> dict[str, float]:
    """mean(a) - mean(b) with Welch's t, the exact two-sided permutation p-value (over every split
    of the pooled values into groups of these sizes: twice the smaller of the shares of splits whose
    difference is at least, or at most, this one; with groups of equal size, the share whose
    difference is at least as large in absolute value) and a 95 % percentile bootstrap interval
    (each group's seeds resampled on their own, from a fixed stream so that RESULTS.md is
    reproducible)."""

    def difference(x, y, axis=-1):  # vectorized over resamples, as scipy.stats calls it
        return np.mean(x, axis=axis) - np.mean(y, axis=axis)

    welch = stats.ttest_ind(a, b, equal_var=False)
    permutation = stats.permutation_test((a, b), difference, permutation_type="independent", n_resamples=np.inf)
    interval = stats.bootstrap(
        (a, b), difference, n_resamples=10_000, method="percentile", rng=np.random.default_rng(0)
    ).confidence_interval
    return {"difference": difference(a, b), "welch_t": welch.statistic, "p_value": permutation.pvalue,
            "low": interval.low, "high": interval.high}  # fmt: skip


def cells_read_together(group: str, cells: list[sweep.Cell]) -> list[sweep.Cell]:
    """A group's cells and, from the whole grid, the rows its comparisons name on the same script,
    env, budget and seeds (each run once: a run shared by two groups is one record)."""
    own = [cell for cell in cells if cell.group == group]
    labels = {label for pair in COMPARISONS.get(group, ()) for label in pair}
    budgets = {cell.total_timesteps for cell in own} | ({READ_INSIDE[group]} if group in READ_INSIDE else set())
    keys = {(cell.script, cell.env_id, steps, cell.seed) for cell in own for steps in budgets}
    others = [cell for cell in sweep.grid() if cell.label in labels
              and (cell.script, cell.env_id, cell.total_timesteps, cell.seed) in keys]  # fmt: skip
    return list({cell.run_id: cell for cell in own + others}.values())


def difference_lines(group: str, cells: list[sweep.Cell], records: dict) -> list[str]:
    """The group's comparisons (COMPARISONS), per env and budget, on the final return and on the
    mean of the last 20 evaluations (where every record of both rows keeps them); and at a budget
    read inside the group's longer runs (READ_INSIDE), their rows marked so."""
    values: dict[tuple, list[dict]] = {}
    own = [cell for cell in cells if cell.group == group]
    inside = READ_INSIDE.get(group)
    for cell in cells_read_together(group, cells):
        if cell.run_id in records:
            values.setdefault((cell.env_id, cell.total_timesteps, cell.label), []).append(records[cell.run_id])
            if cell in own and inside and (early := read_inside(records[cell.run_id], inside)):
                values.setdefault((cell.env_id, inside, cell.label), []).append(early)
    lines = ["| env | steps | row | against | metric | difference of means | Welch t | permutation p "
             "| 95 % bootstrap interval |", "|---|---|---|---|---|---|---|---|---|"]  # fmt: skip
    budgets = [(cell.env_id, steps) for cell in own for steps in (cell.total_timesteps, inside) if steps]
    own_labels, longest = {cell.label for cell in own}, max((cell.total_timesteps for cell in own), default=0)
    for env_id, steps in dict.fromkeys(budgets):
        for row, against in COMPARISONS.get(group, ()):
            marked = [f"{label}, first {steps:,} of {longest:,}" if steps == inside and label in own_labels
                      else label for label in (row, against)]  # fmt: skip
            for metric, value in METRICS.items():
                a = [value(record) for record in values.get((env_id, steps, row), [])]
                b = [value(record) for record in values.get((env_id, steps, against), [])]
                if len(a) > 1 and len(b) > 1 and None not in a + b:
                    d = difference_of_means(a, b)
                    lines.append(f"| {env_id} | {steps:,} | {marked[0]} ({len(a)}) | {marked[1]} ({len(b)}) | {metric} | "
                                 f"{d['difference']:.0f} | {d['welch_t']:.2f} | {d['p_value']:.3f} | "
                                 f"{d['low']:.0f} to {d['high']:.0f} |")  # fmt: skip
    return lines + [""] if len(lines) > 2 else []


# the cross-task aggregates: the fewest tasks worth aggregating, and the bootstrap's resamples
# (rliable's own examples take 2000 for the probability of improvement, which runs one
# Mann-Whitney test per task and resample)
AGGREGATE_MIN_TASKS = 3
AGGREGATE_RESAMPLES = 2000


def improvement_and_iqm(head: np.ndarray, gaussian: np.ndarray) -> np.ndarray:
    """Of two (seeds x tasks) score arrays: the probability that a run of the head beats a run of
    the gaussian (on each task, then averaged over tasks), and the interquartile mean of the head's
    runs, each divided by the gaussian's mean on its task."""
    normalized = head / gaussian.mean(axis=0)
    return np.array([metrics.probability_of_improvement(head, gaussian), metrics.aggregate_iqm(normalized)])


def across_tasks(cells: list[sweep.Cell], records: dict, metric: str) -> dict[tuple[str, int], dict[str, dict]]:
    """Per script and budget, and per head: the tasks (envs) where the head's default row and the
    gaussian's both have a record of each of the grid's seeds (sweep.SEEDS, so that every task
    weighs the same) and, where there are at least AGGREGATE_MIN_TASKS, the point estimates and
    95 % stratified bootstrap intervals of improvement_and_iqm over them."""
    value = METRICS[metric]
    scores: dict[tuple, dict[int, float]] = {}  # (script, steps, head, env) -> seed -> score
    for cell in cells:
        score = value(records[cell.run_id]) if cell.run_id in records else None
        # a head's default row only: a label that is the head's name and nothing more, so rows with
        # other settings, environments, value loss or Fisher batch (and the library's PPO) stay out
        if cell.label == cell.head and cell.seed in sweep.SEEDS and score is not None:
            scores.setdefault((cell.script, cell.total_timesteps, cell.head, cell.env_id), {})[cell.seed] = score
    complete = {key: [seeds[seed] for seed in sweep.SEEDS] for key, seeds in scores.items()
                if len(seeds) == len(sweep.SEEDS)}  # fmt: skip
    estimates: dict[tuple[str, int], dict[str, dict]] = {}
    for script, steps, head in dict.fromkeys(key[:3] for key in complete):
        # scores are normalized by the gaussian's mean: only tasks where every gaussian seed scored above 0
        tasks = [key[3] for key in complete if key[:3] == (script, steps, "gaussian")
                 and (script, steps, head, key[3]) in complete and min(complete[key]) > 0]  # fmt: skip
        if head == "gaussian" or len(tasks) < AGGREGATE_MIN_TASKS:
            continue
        head_scores = np.array([complete[script, steps, head, env] for env in tasks]).T
        gaussian_scores = np.array([complete[script, steps, "gaussian", env] for env in tasks]).T
        # rliable resamples each row's seeds within every task, the two rows independently (so the
        # normalization carries the uncertainty of the gaussian's mean too), from NumPy's global
        # stream (it does not use its random_state argument): seeded here, RESULTS.md is reproducible
        np.random.seed(0)
        point, interval = library.get_interval_estimates(
            {head: [head_scores, gaussian_scores]}, improvement_and_iqm, reps=AGGREGATE_RESAMPLES
        )
        estimates.setdefault((script, steps), {})[head] = {"tasks": tasks, "point": point[head],
                                                           "interval": interval[head]}  # fmt: skip
    return estimates


def across_tasks_lines(cells: list[sweep.Cell], records: dict) -> list[str]:
    """RESULTS.md's section of the cross-task aggregates (across_tasks) on both metrics, with a
    figure of the final return's per script and budget (plot_across_tasks)."""
    rows, figures = [], []
    for metric in METRICS:
        for (script, steps), heads in across_tasks(cells, records, metric).items():
            for head, estimate in heads.items():
                (improvement, iqm), (low, high) = estimate["point"], estimate["interval"]
                rows.append(f"| {script} | {steps:,} | {head} | {', '.join(estimate['tasks'])} | {metric} | "
                            f"{improvement:.2f} | {low[0]:.2f} to {high[0]:.2f} | {iqm:.2f} | "
                            f"{low[1]:.2f} to {high[1]:.2f} |")  # fmt: skip
            if metric == "final return":
                figures.append(plot_across_tasks(script, steps, heads))
    if not rows:
        return []
    seeds = ", ".join(map(str, sweep.SEEDS))
    lines = [
        "## Across tasks",
        "",
        f"Per script and budget, over the tasks (envs) where a head's row and the gaussian's both have records of seeds {seeds}",
        f"(at least {AGGREGATE_MIN_TASKS} tasks). Only the rows with the script's defaults: rows with other settings, environments,",
        "value loss or Fisher batch, and the library's PPO, are never pooled with them. A task counts only where",
        "every gaussian seed scored above 0 (the scores are divided by the gaussian's mean).",
        "P(head > gaussian): the probability of improvement, the chance that a run of the head beats a run of the",
        "gaussian on a task (Mann-Whitney U over their seed pairs), averaged over the tasks; 0.5 is no difference.",
        "IQM: the interquartile mean (the mean of the middle 50 %) of the head's runs on all the tasks, each divided",
        "by the gaussian's mean on its task; 1 is the gaussian's level.",
        f"95 % stratified bootstrap intervals (rliable, Agarwal et al. 2021; {AGGREGATE_RESAMPLES} resamples): each resample draws",
        "the seeds of both rows anew within every task, so the IQM's interval carries the uncertainty of the",
        "gaussian's mean too. On the final return and on the last 20 evaluations (where every record of both rows",
        "keeps them); the figure shows the final return.",
        "",
        "| script | steps | head | tasks | metric | P(head > gaussian) | 95 % interval | IQM, gaussian = 1 | 95 % interval |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    return lines + rows + [""] + [line for figure in figures for line in (f"![{figure[:-4]}]({figure})", "")]


def plot_across_tasks(script: str, steps: int, heads: dict[str, dict]) -> str:
    """The final return's cross-task aggregates of one script and budget, drawn by rliable: a bar
    per head over its interval, a tick at its point estimate. Returns the figure's file name."""
    names = {head: f"{head} ({len(estimate['tasks'])} tasks)" for head, estimate in heads.items()}
    row_height = 0.6  # inches a head
    figure, axes = plot_utils.plot_interval_estimates(
        {names[head]: estimate["point"] for head, estimate in heads.items()},
        {names[head]: estimate["interval"] for head, estimate in heads.items()},
        metric_names=["P(head > gaussian)", "IQM, gaussian = 1"],
        xlabel=f"{script}, {steps:,} steps, final return (95 % stratified bootstrap intervals)",
        xlabel_y_coordinate=-0.5 / (row_height * len(heads)),  # 0.5 in below the figure, any height
        subfigure_width=4.5,
        row_height=row_height,
    )
    for axis, level in zip(axes, (0.5, 1.0), strict=True):  # no difference from the gaussian
        axis.axvline(level, color="k", linestyle="--", linewidth=1)
    name = f"aggregate_{script}_{budget_name(steps)}.png"
    figure.savefig(sweep.BENCHMARKS / name, dpi=100, bbox_inches="tight")
    plt.close(figure)
    return name


def budget_name(steps: int) -> str:
    return f"{steps // 1_000_000}M" if steps >= 1_000_000 else f"{steps // 1000}k"


def figure_stem(group: str, env_id: str, steps: int, cells: list[sweep.Cell]) -> str:
    """A figure's name: the group and env, and the budget where the group runs several on the env
    (runs of different lengths never share a figure)."""
    budgets = {cell.total_timesteps for cell in cells if cell.group == group and cell.env_id == env_id}
    return f"{group}_{env_id}{'_' + budget_name(steps) if len(budgets) > 1 else ''}"


def aggregate(cells: list[sweep.Cell]) -> None:
    """RESULTS.md: one table per group, mean and std over seeds of the final deterministic
    evaluation return and of steps/s, its comparisons and learning-curve PNGs; then the
    aggregates across tasks and the reading."""
    records = {record["run_id"]: record for record in load_records()}
    lines = [
        "# Results",
        "",
        "Generated by `python benchmarks/results.py` from benchmarks/records/.",
        "",
    ]
    if MISSING:  # a RESULTS.md without them does not pass for a whole one
        print(f"statistics and figures left out: {MISSING} is not installed (pip install -r requirements-bench.txt)")
        lines += [f"Statistics and figures left out: {MISSING} was not installed (requirements-bench.txt).", ""]
    else:
        plot_curves(cells, records)
    lines += [
        "Final return: deterministic evaluation (10 episodes) at the end of each run, mean +- sample standard",
        "deviation (ddof 1) over seeds; then each seed's value, in seed order.",
        "Last 20 evaluations: the paper's metric, each run's mean over its last 20 deterministic evaluations",
        "(every 10 iterations, 5 episodes; the final one 10; all of them in a run of fewer), mean +- sample",
        "std over seeds; '-' where a",
        "record keeps no such values (a long run recorded before they were kept) or the run has no",
        "periodic evaluations. A comparison row 'first 3,000,000 of 10,000,000' reads a 10M run of a",
        "constant learning rate at 3M: its last 20 evaluations up to 3M (READ_INSIDE).",
        "Training return: the stochastic policy's episodes in the last 1 % of each run's steps (the last",
        "point of its learning curve), mean over seeds.",
        "Steps/s as measured inside the sweep, where --workers runs share the machine (benchmarks/speed.py",
        "measures speed alone).",
        "Code: the commit checked out when each row's records were written (a resumed run may have begun",
        "on an earlier one); 'earlier': made before records kept it (before a15132d; the reading says",
        "which code those rows ran).",
        "",
    ]
    for group in dict.fromkeys(cell.group for cell in cells):
        group_cells = [cell for cell in cells if cell.group == group]
        example = (
            " ".join(group_cells[0].command()[1:])
            .replace(str(sweep.ROOT) + "/", "")
            .replace(str(sweep.RUNS), "benchmarks/runs")
        )
        seeds = ", ".join(map(str, sorted({cell.seed for cell in group_cells})))
        lines += [f"## {group}", "", f"Each run, e.g.: `python {example}` (seeds {seeds}).", ""]
        lines += [
            "| script | env | head | K | steps | seeds done | final return | per seed | last 20 evaluations "
            "| training return | steps/s | code |"
        ]
        lines += ["|---|---|---|---|---|---|---|---|---|---|---|---|"]
        rows = {}
        for cell in group_cells:
            rows.setdefault((cell.script, cell.env_id, cell.label, cell.num_bins, cell.total_timesteps), []).append(
                cell
            )
        for (script, env_id, label, num_bins, steps), row_cells in rows.items():
            done = [records[cell.run_id] for cell in row_cells if cell.run_id in records]
            returns = [record["final_eval_mean"] for record in done]
            speed = [record["steps_per_second"] for record in done]
            result = f"{np.mean(returns):.0f} +- {np.std(returns, ddof=1):.0f}" if len(returns) > 1 else "-"
            if len(returns) == 1:
                result = f"{returns[0]:.0f} (one seed)"
            per_seed = ", ".join(f"{value:.0f}" for value in returns) or "-"
            paper = [last_evaluations_mean(record) for record in done]
            paper = [value for value in paper if value is not None and len(paper) == len(done)]
            paper_metric = f"{np.mean(paper):.0f} +- {np.std(paper, ddof=1):.0f}" if len(paper) > 1 else "-"
            if len(paper) == 1:
                paper_metric = f"{paper[0]:.0f} (one seed)"
            rate = f"{np.mean(speed):.0f}" if speed else "-"
            last = [record["episodic_return"][-1][1] for record in done if record["episodic_return"]]
            training = f"{np.mean(last):.0f}" if last else "-"
            k = num_bins if row_cells[0].policy in sweep.DISCRETE_HEADS else "-"
            code = ", ".join(sorted({record.get("commit", "earlier") for record in done})) or "-"
            lines.append(
                f"| {script} | {env_id} | {label} | {k} | {steps:,} | {len(done)}/{len(row_cells)} | {result} | {per_seed} | {paper_metric} | {training} | {rate} | {code} |"
            )
        lines.append("")
        lines += [] if MISSING else difference_lines(group, cells, records)
        for env_id, steps in dict.fromkeys((cell.env_id, cell.total_timesteps) for cell in group_cells):
            stem = figure_stem(group, env_id, steps, cells)  # the plots of plot_curves
            for figure in (f"curves_{stem}.png", f"end_bin_share_{stem}.png"):
                if (sweep.BENCHMARKS / figure).exists():
                    lines += [f"![{figure[:-4]}]({figure})", ""]
    lines += [] if MISSING else across_tasks_lines(cells, records)
    machines = sorted({record["machine"] for record in records.values()})
    lines += [f"Machines: {'; '.join(machines) or 'none yet'}.", ""]
    # the reading of the tables is written by hand (benchmarks/reading.md) and copied in as it
    # is: after new records, read it against the tables again
    reading = sweep.BENCHMARKS / "reading.md"
    if reading.exists():
        lines += [reading.read_text().rstrip(), ""]
    (sweep.BENCHMARKS / "RESULTS.md").write_text("\n".join(lines))
    print(f"wrote {sweep.BENCHMARKS / 'RESULTS.md'} from {len(records)} records")


def plot_curves(cells: list[sweep.Cell], records: dict) -> None:
    # the training return of every row, and the end-bin mode share of the discrete heads (the
    # share of states whose modal bin is -1 or +1: near 1 means bang-bang control)
    figures = (("episodic_return", "training episode return", "curves"),
               ("end_bin_mode_share", "end-bin mode share", "end_bin_share"))  # fmt: skip
    for group in dict.fromkeys(cell.group for cell in cells):
        shown = cells_read_together(group, cells)  # with the rows the group is read against
        for env_id, steps in dict.fromkeys(
            (cell.env_id, cell.total_timesteps) for cell in cells if cell.group == group
        ):
            for key, ylabel, prefix in figures:
                rows = {}
                for cell in shown:
                    record = records.get(cell.run_id)
                    if cell.env_id == env_id and cell.total_timesteps == steps and record and record.get(key):
                        rows.setdefault(f"{cell.script} {cell.label}", []).append(record[key])
                if not rows:
                    continue
                figure, axis = plt.subplots(figsize=(7, 4.5))
                for label, curves in rows.items():
                    grid_steps = np.linspace(0, max(curve[-1][0] for curve in curves), 100)
                    values = np.array([np.interp(grid_steps, *zip(*curve, strict=True)) for curve in curves])
                    mean = values.mean(0)
                    spread = values.std(0, ddof=1) if len(curves) > 1 else np.zeros_like(mean)
                    axis.plot(grid_steps, mean, label=f"{label} ({len(curves)} seeds)")
                    axis.fill_between(grid_steps, mean - spread, mean + spread, alpha=0.2)
                axis.set_xlabel("environment steps")
                axis.set_ylabel(ylabel)
                axis.set_title(f"{group}: {env_id}, {steps:,} steps (mean +- sample std over seeds)", fontsize=10)
                axis.legend(fontsize=8)
                figure.tight_layout()
                figure.savefig(sweep.BENCHMARKS / f"{prefix}_{figure_stem(group, env_id, steps, cells)}.png", dpi=100)
                plt.close(figure)


if __name__ == "__main__":
    # the sweep's groups in its order: what `python benchmarks/sweep.py --aggregate-only` reads
    aggregate(sweep.selected_cells(sweep.Args().groups))
