"""Run a grid of training runs as independent processes; benchmarks/results.py reads their records
into RESULTS.md.

Every finished run leaves a small record, benchmarks/records/<run id>.json (its summary.json
and a down-sampled learning curve), which is meant to be committed: the sweep skips every run
whose record exists, so it resumes from what is committed, on any machine, and RESULTS.md is
regenerated from the records alone. Runs write a checkpoint every 10 iterations: after a
Ctrl-C (or a kill) the next sweep continues an unfinished run from its checkpoint, when its
run folder (benchmarks/runs/, not committed) is still there. To continue on another machine,
stop the sweep, pack the unfinished run folders (--pack-unfinished: benchmarks/unfinished/, one
.tar.gz each, meant to be committed) and commit them: a sweep there unpacks a run's folder before
it continues the run, and a later pack drops the packs of runs recorded since.

Usage:
    python benchmarks/sweep.py --workers 2                 # run what is missing, then rewrite RESULTS.md
    python benchmarks/sweep.py --groups ppo-heads --workers 2
    python benchmarks/sweep.py --list-runs                    # show the grid and what is done
    python benchmarks/sweep.py --aggregate-only            # only rewrite RESULTS.md and plots (results.py)
    python benchmarks/sweep.py --pack-unfinished           # carry unfinished runs to another machine
    python benchmarks/sweep.py --slurm sweep.sbatch        # the same grid as a SLURM array
"""

from __future__ import annotations

import json
import os
import platform
import shlex
import shutil
import signal
import subprocess
import sys
import tarfile
import threading
import time
from concurrent.futures import ThreadPoolExecutor, as_completed
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import tyro

ROOT = Path(__file__).resolve().parent.parent
BENCHMARKS = ROOT / "benchmarks"
RECORDS = BENCHMARKS / "records"
RUNS = BENCHMARKS / "runs"  # full run folders (TensorBoard logs); not committed
UNFINISHED = BENCHMARKS / "unfinished"  # packed run folders of unfinished runs; committed
SEEDS = (1, 2, 3)
DISCRETE_HEADS = ("gibbs", "ordinal", "unimodal", "discrete-gaussian")  # the heads that take --num-bins
# the settings a cell may carry (Cell.settings): the short name its row and run id give each flag
SETTING_NAMES = {"learning-rate": "lr", "no-anneal-lr": "constant", "gamma": "gamma", "min-std": "min std"}
RELEASED_SETTINGS = (("learning-rate", "1e-4"), ("no-anneal-lr", ""))  # the paper's released run script
PAPER_SETTINGS = (("learning-rate", "2e-5"), ("no-anneal-lr", ""), ("gamma", "0.98"))  # the paper's text
# a floor under the gaussian's std: the std of unimodal (poisson)'s sampled actions, per dimension in
# [-1, 1] units, over the states of 10 episodes of each of its Humanoid 3M runs' final checkpoints
# (seeds 1-3: 0.281, 0.239, 0.300; their mean 0.273, and over all their states 0.270: benchmarks/reading.md)
FLOOR_SETTINGS = (("min-std", "0.27"),)


@dataclass(frozen=True)
class Cell:
    """One training run of the grid."""

    group: str
    script: str
    env_id: str
    policy: str
    seed: int
    total_timesteps: int
    num_bins: int = 11
    variant: str = "poisson"
    """--unimodal-variant of a unimodal run; an ordinal run's --ordinal-variant (formula unless released)"""
    learn_tau: bool = False
    num_envs: int = 1
    """environments stepped in one process; each takes 2048 / num_envs steps per update"""
    library_value_loss: bool = False
    """PPO with the library's value loss: no clipping, weight 0.5 on the squared error"""
    fvp_subsample: int = 1
    """TRPO's --fvp-subsample (1, the default: the whole batch; 5: baselines' trpo_mpi)"""
    settings: tuple[tuple[str, str], ...] = ()
    """other settings than the script's defaults, as (flag without its dashes, value) pairs (value ""
    for a switch); the row and the run id name them (SETTING_NAMES), so they are never pooled with
    the default rows"""

    def settings_name(self, separator: str) -> str:
        return separator.join(f"{SETTING_NAMES[flag]} {value}".strip() for flag, value in self.settings)

    @property
    def head(self) -> str:
        """The policy head with its variant: the label of its row with the script's defaults."""
        name = self.policy
        if self.policy == "unimodal":
            name += f" ({self.variant}{', learned tau' if self.learn_tau else ''})"
        if self.policy == "ordinal" and self.variant == "released":
            name += " (released)"
        if self.policy in DISCRETE_HEADS and self.num_bins != 11:  # K 11 is every script's default
            name += f", K {self.num_bins}"
        return name

    @property
    def label(self) -> str:
        """The row this run belongs to in RESULTS.md (all seeds together): its head, then what else
        differs from the script's defaults."""
        name = self.head
        if self.num_envs > 1:
            name += f", {self.num_envs} envs"
        if self.library_value_loss:
            name += ", library value loss"
        if self.script == "peer":
            name += " (library PPO)"
        if self.script == "trpo" and self.fvp_subsample > 1:
            name += f", Fisher on every {self.fvp_subsample}th sample"
        if self.settings:
            name += f", {self.settings_name(' ')}"
        return name

    @property
    def run_id(self) -> str:
        variant = f"-{self.variant}" if self.policy == "unimodal" else ""
        variant += "-released" if self.policy == "ordinal" and self.variant == "released" else ""
        tau = "-learn-tau" if self.learn_tau else ""
        envs = f"__E{self.num_envs}" if self.num_envs > 1 else ""
        envs += "__mse" if self.library_value_loss else ""
        envs += f"__fvp{self.fvp_subsample}" if self.script == "trpo" and self.fvp_subsample > 1 else ""
        envs += f"__{self.settings_name('_').replace(' ', '')}" if self.settings else ""
        return f"{self.script}__{self.env_id}__{self.policy}{variant}{tau}__K{self.num_bins}__{self.total_timesteps}{envs}__s{self.seed}"

    def command(self) -> list[str]:
        if self.script == "peer":  # the library's PPO (gaussian), benchmarks/peer_ppo.py: no checkpoints
            return [sys.executable, str(BENCHMARKS / "peer_ppo.py"), "--env-id", self.env_id, "--seed", str(self.seed),
                    "--total-timesteps", str(self.total_timesteps), "--output-dir", str(RUNS), "--run-name", self.run_id]  # fmt: skip
        command = [sys.executable, str(ROOT / f"{self.script}_unimodal.py"), "--env-id", self.env_id]
        command += ["--policy", self.policy, "--seed", str(self.seed), "--total-timesteps", str(self.total_timesteps)]
        command += ["--output-dir", str(RUNS), "--run-name", self.run_id, "--torch-threads", "1"]
        if self.policy in DISCRETE_HEADS:
            command += ["--num-bins", str(self.num_bins)]
        if self.policy == "unimodal":
            command += ["--unimodal-variant", self.variant]
        if self.policy == "ordinal" and self.variant == "released":
            command += ["--ordinal-variant", "released"]
        if self.learn_tau:
            command += ["--learn-tau"]
        if self.num_envs > 1:
            command += ["--num-envs", str(self.num_envs), "--num-steps", str(2048 // self.num_envs)]
        if self.library_value_loss:
            command += ["--no-clip-vloss", "--vf-coef", "1.0"]
        if self.script == "trpo" and self.fvp_subsample > 1:
            command += ["--fvp-subsample", str(self.fvp_subsample)]
        for flag, value in self.settings:
            command += [f"--{flag}", value] if value else [f"--{flag}"]
        # a checkpoint every 10 iterations: a sweep stopped with Ctrl-C (or killed) continues
        # the run from its last checkpoint rather than from step 0 (with fresh episodes)
        command += ["--save-model", "--save-every", "10"]
        checkpoint = RUNS / self.run_id / "checkpoint.pt"
        if checkpoint.exists():
            command += ["--resume", str(checkpoint)]
        return command


def grid() -> list[Cell]:
    cells = []
    # the released code's per-bin transform (unimodal and ordinal) beside every head, where the
    # paper claims its gains
    released = [("unimodal", "released"), ("ordinal", "released")]
    for env_id in ("Hopper-v4", "HalfCheetah-v4", "Walker2d-v4"):
        for policy in ("gaussian", "gaussian-tanh", "beta", "gibbs", "ordinal", "unimodal"):
            cells += [Cell("ppo-heads", "ppo", env_id, policy, seed, 300_000) for seed in SEEDS]
        if env_id != "Hopper-v4":  # Hopper's released unimodal rows are in unimodal-variants
            for policy, variant in released:
                cells += [Cell("ppo-heads", "ppo", env_id, policy, seed, 300_000, variant=variant) for seed in SEEDS]
    # Humanoid, the paper's headline (unimodal 7072, gibbs 5443, ordinal 4941, gaussian 4886 at
    # 10M steps): those four heads and both released transforms
    for policy in ("gaussian", "unimodal", "gibbs", "ordinal"):
        cells += [Cell("ppo-humanoid", "ppo", "Humanoid-v4", policy, seed, 1_000_000) for seed in SEEDS]
    for policy, variant in released:
        cells += [
            Cell("ppo-humanoid", "ppo", "Humanoid-v4", policy, seed, 1_000_000, variant=variant) for seed in SEEDS
        ]
    # the released code's own Humanoid budget, with the defaults (reading.md's 3M paragraph)
    for policy, variant in [("gaussian", "poisson"), ("unimodal", "poisson"), ("unimodal", "released")]:
        cells += [Cell("humanoid-3m", "ppo", "Humanoid-v4", policy, seed, 3_000_000, variant=variant) for seed in SEEDS]
    # TRPO with the Fisher of the whole batch (the default) and of every fifth sample (baselines')
    for script, fvp_subsample in (("trpo", 1), ("trpo", 5), ("acktr", 1)):
        for policy in ("gaussian", "unimodal"):
            cells += [Cell("trpo-acktr", script, "Hopper-v4", policy, seed, 300_000, fvp_subsample=fvp_subsample)
                      for seed in SEEDS]  # fmt: skip
    for variant in ("poisson", "paper", "released"):
        for learn_tau in (False, True):
            cells += [Cell("unimodal-variants", "ppo", "Hopper-v4", "unimodal", seed, 300_000, variant=variant,
                           learn_tau=learn_tau) for seed in SEEDS]  # fmt: skip
    # does --num-envs 8 (the long-run setting) change what PPO learns? the 1-env rows are ppo-heads'
    for policy in ("gaussian", "unimodal"):
        for num_envs in (1, 8):
            cells += [
                Cell("ppo-num-envs", "ppo", "Hopper-v4", policy, seed, 300_000, num_envs=num_envs) for seed in SEEDS
            ]
    # the defaults of every script learn InvertedPendulum, on seeds the learning tests do not use
    for script, steps, policies in (("ppo", 50_000, ["unimodal"]), ("trpo", 100_000, ["gaussian", "unimodal"]),
                                    ("acktr", 100_000, ["gaussian", "unimodal"])):  # fmt: skip
        for policy in policies:
            cells += [
                Cell("inverted-pendulum", script, "InvertedPendulum-v4", policy, seed, steps) for seed in (4, 5, 6)
            ]
    # the paper's headline at its budget (PPO Humanoid: unimodal 7072 against gaussian 4886 at 10M
    # steps; HumanoidStandup 266878 against 189911), and Ant, which its table has beside the others
    for group, env_id, steps in (("humanoid-10m", "Humanoid-v4", 10_000_000),
                                 ("humanoidstandup", "HumanoidStandup-v4", 1_000_000)):  # fmt: skip
        for policy in ("gaussian", "unimodal"):
            cells += [Cell(group, "ppo", env_id, policy, seed, steps) for seed in SEEDS]
    for policy in ("gaussian", "gaussian-tanh", "beta", "gibbs", "ordinal", "unimodal"):
        cells += [Cell("ppo-heads", "ppo", "Ant-v4", policy, seed, 300_000) for seed in SEEDS]
    # the headline with the learning rate of the paper's released run script, and with the paper's
    # stated settings (its minibatch of 64 is the default); a constant rate makes their first 3M
    # steps what a 3M run would do
    for group, settings in (("humanoid-10m-released", RELEASED_SETTINGS), ("humanoid-10m-paper", PAPER_SETTINGS)):
        for policy in ("gaussian", "unimodal"):
            cells += [Cell(group, "ppo", "Humanoid-v4", policy, seed, 10_000_000, settings=settings) for seed in SEEDS]
    # if unimodal's 3M gain on Humanoid is a width that cannot collapse, a gaussian whose std cannot
    # fall below unimodal's should match it (beside the gaussian, unimodal and discrete-gaussian 3M rows)
    cells += [Cell("gaussian-floor", "ppo", "Humanoid-v4", "gaussian", seed, 3_000_000, settings=FLOOR_SETTINGS)
              for seed in SEEDS]  # fmt: skip
    # where the gain comes from: the gaussian discretized onto the same bins, beside every head
    # (discretization alone), and on Humanoid beside gaussian and unimodal (poisson) at 1M and 3M
    for env_id in ("Hopper-v4", "HalfCheetah-v4", "Walker2d-v4", "Ant-v4"):
        cells += [Cell("discrete-gaussian", "ppo", env_id, "discrete-gaussian", seed, 300_000) for seed in SEEDS]
    for steps in (1_000_000, 3_000_000):
        cells += [Cell("discrete-gaussian", "ppo", "Humanoid-v4", "discrete-gaussian", seed, steps) for seed in SEEDS]
    # the paper's largest gap (TRPO Humanoid: unimodal 4993 against gaussian 2955 at 10M steps)
    for policy in ("gaussian", "unimodal"):
        cells += [Cell("trpo-humanoid", "trpo", "Humanoid-v4", policy, seed, 3_000_000) for seed in SEEDS]
    # is the gaussian baseline as strong as the library's PPO with the same settings? ours with
    # its defaults, ours with the library's value loss, the library (benchmarks/peer_ppo.py)
    for group, envs, seeds in (("baseline-hopper", ["Hopper-v4"], range(1, 9)),
                               ("baseline-more", ["Walker2d-v4", "HalfCheetah-v4"], range(1, 6))):  # fmt: skip
        for env_id in envs:
            for script, library_value_loss in (("ppo", False), ("ppo", True), ("peer", False)):
                cells += [Cell(group, script, env_id, "gaussian", seed, 300_000, library_value_loss=library_value_loss)
                          for seed in seeds]  # fmt: skip
    # ACKTR where the paper's figure claims a large margin for unimodal (Walker2d, Swimmer,
    # HalfCheetah, Humanoid; K = 9, 11, 15 against the gaussian), with ACKTR's defaults
    for env_id, steps, bins in (("Walker2d-v4", 1_000_000, (9, 11, 15)), ("HalfCheetah-v4", 1_000_000, (9, 11, 15)),
                                ("Swimmer-v4", 1_000_000, (9, 11, 15)), ("Humanoid-v4", 3_000_000, (11,))):  # fmt: skip
        cells += [Cell("acktr-paper", "acktr", env_id, "gaussian", seed, steps) for seed in SEEDS]
        for num_bins in bins:
            cells += [
                Cell("acktr-paper", "acktr", env_id, "unimodal", seed, steps, num_bins=num_bins) for seed in SEEDS
            ]
    # two short runs (about a minute) to try a cluster before a real grid: README's "On a cluster"
    cells += [
        Cell("cluster-smoke", "ppo", "InvertedPendulum-v4", policy, 1, 81_920) for policy in ("gaussian", "unimodal")
    ]
    return cells


@dataclass
class Args:
    groups: list[str] = field(
        default_factory=lambda: ["ppo-heads", "trpo-acktr", "unimodal-variants", "ppo-humanoid", "ppo-num-envs",
                                 "inverted-pendulum", "humanoid-3m", "baseline-hopper", "baseline-more",
                                 "trpo-humanoid", "humanoidstandup", "humanoid-10m", "discrete-gaussian",
                                 "humanoid-10m-released+humanoid-10m-paper", "gaussian-floor", "acktr-paper"]
    )  # fmt: skip
    """groups of the grid to run, in this order; groups joined by "+" (a+b) run seed-major together"""
    workers: int = 2
    """runs in parallel, each a separate process with one torch thread"""
    list_runs: bool = False
    """only print the grid and which runs have records"""
    aggregate_only: bool = False
    """only rewrite RESULTS.md and the plots from the records"""
    slurm: str | None = None
    """write a SLURM array script for the selected groups to this path and exit"""
    run_id: str | None = None
    """internal (SLURM array task): run the run with this id of the selected groups (--list-runs)"""
    max_runs: int | None = None
    """stop starting new runs after this many (for a sweep spread over several sessions)"""
    pack_unfinished: bool = False
    """only pack the folder of every unfinished run that has a checkpoint into benchmarks/unfinished/
    (stop the sweep first: its runs save a checkpoint as they stop) and drop the packs of recorded runs"""


def record_path(cell: Cell) -> Path:
    return RECORDS / f"{cell.run_id}.json"


def read_scalars(run_dir: Path) -> dict[str, list]:
    """Every TensorBoard scalar of a run folder, read once: tag -> its events (step, value)."""
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    accumulator = EventAccumulator(str(run_dir), size_guidance={"scalars": 0})
    accumulator.Reload()
    return {tag: accumulator.Scalars(tag) for tag in accumulator.Tags()["scalars"]}


def learning_curve(scalars: dict[str, list], tag: str, points: int = 100) -> list[tuple[int, float]]:
    """The scalar `tag`, averaged into at most `points` bins."""
    if tag not in scalars:
        return []
    steps = np.array([event.step for event in scalars[tag]])
    values = np.array([event.value for event in scalars[tag]])
    if len(steps) <= points:
        return [(int(s), float(v)) for s, v in zip(steps, values, strict=True)]
    edges = np.linspace(steps.min(), steps.max() + 1, points + 1)
    curve = []
    for low, high in zip(edges[:-1], edges[1:], strict=True):
        inside = (steps >= low) & (steps < high)
        if inside.any():
            curve.append((int(steps[inside].max()), float(values[inside].mean())))
    return curve


def final_scalars(scalars: dict[str, list], prefix: str = "head/") -> dict[str, float]:
    """The last logged value of every scalar under `prefix` (the head diagnostics: tau, Poisson
    rate, modal mass, end-bin mode share, gaussian std, ...)."""
    return {tag: float(events[-1].value) for tag, events in scalars.items() if tag.startswith(prefix)}


def pack_path(cell: Cell) -> Path:
    return UNFINISHED / f"{cell.run_id}.tar.gz"


def pack_unfinished(cells: list[Cell]) -> None:
    """Each unfinished run's folder (checkpoint and TensorBoard logs) as one .tar.gz to commit, so
    that a sweep on another machine continues the run; a recorded run's pack is dropped."""
    for cell in {cell.run_id: cell for cell in cells}.values():
        run_dir, pack = RUNS / cell.run_id, pack_path(cell)
        if record_path(cell).exists():
            if pack.exists():
                pack.unlink()
                print(f"dropped {pack.relative_to(BENCHMARKS)} ({cell.run_id} is recorded)")
        elif (run_dir / "checkpoint.pt").exists():
            UNFINISHED.mkdir(parents=True, exist_ok=True)
            temporary = pack.with_suffix(".tmp")
            with tarfile.open(temporary, "w:gz") as archive:
                archive.add(run_dir, arcname=cell.run_id)
            os.replace(temporary, pack)
            print(f"packed {pack.relative_to(BENCHMARKS)} ({pack.stat().st_size / 2**20:.1f} MiB)")


def unpack_unfinished(cell: Cell) -> None:
    """A run packed on another machine: its folder, unpacked where the run continues from it. A
    checkpoint already here is this machine's own and at least as recent: it is kept."""
    if pack_path(cell).exists() and not (RUNS / cell.run_id / "checkpoint.pt").exists():
        RUNS.mkdir(parents=True, exist_ok=True)
        with tarfile.open(pack_path(cell)) as archive:
            archive.extractall(RUNS, filter="data")


running: set[subprocess.Popen] = set()  # the training processes this sweep has started and not seen end
stopping = threading.Event()


def stop_runs(signum, frame) -> None:
    """SIGTERM (a scheduler's warning before its time limit, a preemption, a plain kill): every
    running run saves its checkpoint and stops, and no new run starts; the next sweep continues."""
    stopping.set()
    for process in list(running):
        process.terminate()


def train(cell: Cell, run_dir: Path, log: Path) -> int:
    """Start (or continue) the run's training process and wait for it; its exit status."""
    if run_dir.exists() and not (run_dir / "checkpoint.pt").exists():
        shutil.rmtree(run_dir)  # stopped before its first checkpoint: nothing to continue, and a script
        # refuses to start a run in a folder that holds another run's logs
    log.parent.mkdir(parents=True, exist_ok=True)
    with open(log, "a") as output:  # a continued run's log follows the log of its earlier part
        process = subprocess.Popen(cell.command(), cwd=ROOT, stdout=output, stderr=subprocess.STDOUT)
        running.add(process)
        if stopping.is_set():  # the sweep was told to stop while this run was starting
            process.terminate()
        process.wait()
        running.discard(process)
    return process.returncode


def run_cell(cell: Cell) -> str:
    if record_path(cell).exists():
        return f"skip {cell.run_id} (recorded)"
    if stopping.is_set():
        return f"not started {cell.run_id} (the sweep is stopping)"
    start = time.time()
    unpack_unfinished(cell)
    run_dir, log = RUNS / cell.run_id, RUNS / f"{cell.run_id}.log"
    summary = run_dir / "summary.json"
    # a summary of the cell's budget: the run finished and only its record is missing
    if not (summary.exists() and json.loads(summary.read_text())["args"]["total_timesteps"] == cell.total_timesteps):
        returncode = train(cell, run_dir, log)
        if returncode in (130, 143, -2, -15):  # Ctrl-C or SIGTERM: the run saved a checkpoint, if it had begun
            return f"stopped {cell.run_id} at its last checkpoint (the next sweep continues it)"
        if returncode != 0:
            return f"FAILED {cell.run_id} (exit {returncode}, see {log})"
    summary = json.loads(summary.read_text())
    scalars = read_scalars(run_dir)
    record = {
        "cell": cell.__dict__,
        "run_id": cell.run_id,
        "final_eval_mean": summary["final_eval_mean"],
        "final_eval_std": summary["final_eval_std"],
        "steps_per_second": summary["steps_per_second"],
        "wall_time_seconds": summary["wall_time_seconds"],
        "machine": f"{platform.machine()}, {os.cpu_count()} cores, {platform.python_version()}",
        "commit": subprocess.run(
            ["git", "rev-parse", "--short", "HEAD"], cwd=ROOT, capture_output=True, text=True
        ).stdout.strip(),  # fmt: skip
        "finished": time.strftime("%Y-%m-%d %H:%M"),
        "episodic_return": learning_curve(scalars, "charts/episodic_return"),
        "eval_return": learning_curve(scalars, "eval/episodic_return"),
        "end_bin_mode_share": learning_curve(scalars, "head/end_bin_mode_share"),
        "modal_mass": learning_curve(scalars, "head/modal_mass"),
        "tau": learning_curve(scalars, "head/tau"),
        "std": learning_curve(scalars, "head/std"),  # the gaussian heads' width, continuous or discretized
        "episode_length": learning_curve(scalars, "charts/episodic_length"),
        # the paper's metric is the mean of the last 20 evaluations: kept as logged, not binned, and
        # every evaluation with its step, for a reading at a budget inside a longer run
        "last_evaluations": [event.value for event in scalars.get("eval/episodic_return", [])[-20:]],
        "evaluations": [(event.step, event.value) for event in scalars.get("eval/episodic_return", [])],
        "final_head": final_scalars(scalars),
    }
    RECORDS.mkdir(parents=True, exist_ok=True)
    temporary = record_path(cell).with_suffix(".tmp")
    temporary.write_text(json.dumps(record, indent=1))
    os.replace(temporary, record_path(cell))
    return f"done {cell.run_id}: eval {record['final_eval_mean']:.1f}, {time.time() - start:.0f} s"


def write_slurm(path: str, runs: list[Cell], groups: list[str]) -> None:
    """A SLURM array script, one task per run not yet recorded, named by its run id (so that a task
    requeued after the grid changed still continues its own run). 5 minutes before a task's time
    limit SLURM sends it USR1 (--signal): the run saves its checkpoint and stops, and the task puts
    itself back in the queue, where it continues from that checkpoint. A preempted task (--requeue)
    gets SIGTERM, saves and is requeued by SLURM; a cancelled one (scancel) saves and ends."""
    todo = [cell.run_id for cell in runs if not record_path(cell).exists()]
    selection = shlex.join(groups)
    script = f"""#!/bin/bash
#SBATCH --job-name=unimodal-sweep
#SBATCH --array=0-{len(todo) - 1}
#SBATCH --cpus-per-task=1
#SBATCH --time=24:00:00
#SBATCH --signal=B:USR1@300
#SBATCH --requeue
#SBATCH --output={RUNS}/slurm-%A_%a.log
#SBATCH --open-mode=append
# One run of the grid per array task; afterwards, on any node:
#   python benchmarks/sweep.py --groups {selection} --aggregate-only
runs=({" ".join(todo)})
cd {shlex.quote(str(ROOT))}
{shlex.quote(sys.executable)} benchmarks/sweep.py --groups {selection} --run-id "${{runs[$SLURM_ARRAY_TASK_ID]}}" &
trap 'kill -TERM $!; wait $!' TERM
trap 'kill -TERM $!; wait $!; scontrol requeue "${{SLURM_ARRAY_JOB_ID}}_${{SLURM_ARRAY_TASK_ID}}"' USR1
wait $!
"""
    RUNS.mkdir(parents=True, exist_ok=True)  # SLURM writes the task logs there, and does not create it
    Path(path).write_text(script)
    print(f"wrote {path}: {len(todo)} array tasks ({len(runs) - len(todo)} runs recorded); submit with: sbatch {path}")


def run_order(cells: list[Cell], groups: list[str]) -> list[Cell]:
    """The order in which a sweep starts its runs: group by group as --groups lists them (short
    groups first finish first, a long one does not hold them back), and within a group seed-major,
    so that a group cut short has one seed of every cell before a second of any. Groups joined by
    "+" are one group here: seed 1 of all their cells first."""
    position = {group: index for index, joined in enumerate(groups) for group in joined.split("+")}
    return sorted(cells, key=lambda cell: (position[cell.group], cell.seed))


def selected_cells(groups: list[str]) -> list[Cell]:
    """The cells of these groups (groups joined by "+" count one by one), group by group in this order."""
    names = [group for joined in groups for group in joined.split("+")]
    unknown = set(names) - {cell.group for cell in grid()}
    if unknown:
        sys.exit(f"error: unknown group(s) {', '.join(sorted(unknown))}")
    return sorted((cell for cell in grid() if cell.group in names), key=lambda cell: names.index(cell.group))


def main() -> None:
    args = tyro.cli(Args)
    cells = selected_cells(args.groups)
    runs = {cell.run_id: cell for cell in cells}  # a run shared by two groups runs once
    if args.list_runs:
        for index, cell in enumerate(runs.values()):
            print(f"{index:3d} {'done ' if record_path(cell).exists() else 'todo '} {cell.run_id}")
        return
    if args.slurm:
        write_slurm(args.slurm, list(runs.values()), args.groups)
        return
    if args.pack_unfinished:
        pack_unfinished(cells)
        return
    signal.signal(signal.SIGTERM, stop_runs)  # from here on runs start: a SIGTERM stops them at a checkpoint
    if args.run_id is not None:
        if args.run_id not in runs:
            sys.exit(f"error: no run {args.run_id!r} in the groups {' '.join(args.groups)}")
        print(run_cell(runs[args.run_id]), flush=True)
        sys.exit(143 if stopping.is_set() else 0)
    if not args.aggregate_only:
        missing = run_order([cell for cell in runs.values() if not record_path(cell).exists()], args.groups)
        todo = missing[: args.max_runs]
        recorded = len(runs) - len(missing)
        print(f"{recorded} of {len(runs)} runs recorded; starting {len(todo)} with {args.workers} workers")
        pool = ThreadPoolExecutor(args.workers)
        futures = {pool.submit(run_cell, cell): cell for cell in todo}
        try:
            for future in as_completed(futures):
                try:
                    print(future.result(), flush=True)
                except Exception as error:  # noqa: BLE001 - one run's fault (say, a bad summary) stops no other
                    print(f"FAILED {futures[future].run_id} ({type(error).__name__}: {error})", flush=True)
        except KeyboardInterrupt:
            # Ctrl-C reached the running runs too: each saves its checkpoint at the end of the
            # iteration and exits; start nothing new, and the next sweep continues them
            stopping.set()
            print("stopping: the running runs save a checkpoint; run the sweep again to continue", flush=True)
            pool.shutdown(wait=True, cancel_futures=True)
            sys.exit(130)
        pool.shutdown()
        if stopping.is_set():
            sys.exit(143)
    import results  # the reading side, beside this file; it imports this one, so not at the top

    # every group's tables, not only the selected ones' (RESULTS.md is one file for the whole grid)
    results.aggregate(selected_cells(list(dict.fromkeys(Args().groups + args.groups))))


if __name__ == "__main__":
    main()
