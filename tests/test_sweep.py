"""benchmarks/sweep.py: the grid the results table promises, its records and resume (tests/test_results.py
reads them)."""

import importlib.util
import json
import shutil
import signal
import subprocess
import sys
import threading
import time
from dataclasses import replace

import pytest
from conftest import ROOT

spec = importlib.util.spec_from_file_location("sweep", ROOT / "benchmarks" / "sweep.py")
sweep = importlib.util.module_from_spec(spec)
sys.modules["sweep"] = sweep  # dataclasses look their module up by name
spec.loader.exec_module(sweep)


@pytest.fixture
def sandbox(tmp_path, monkeypatch):
    """Point the sweep's folders at a temporary directory."""
    monkeypatch.setattr(sweep, "BENCHMARKS", tmp_path)
    monkeypatch.setattr(sweep, "RECORDS", tmp_path / "records")
    monkeypatch.setattr(sweep, "RUNS", tmp_path / "runs")
    monkeypatch.setattr(sweep, "UNFINISHED", tmp_path / "unfinished")
    return tmp_path


def test_grid_is_the_promised_one():
    cells = sweep.grid()
    unique = {cell.run_id: cell for cell in cells}

    def count(group, **match):
        return len([c for c in cells if c.group == group and all(getattr(c, k) == v for k, v in match.items())])

    # six heads x three envs (two released variants more on HalfCheetah and Walker2d), two heads x two
    # scripts, three variants x two tau settings, six Humanoid heads at 1M and three at 3M
    assert (
        count("ppo-heads") == (6 * 4 + 2 * 2) * 3
        and count("ppo-heads", env_id="Ant-v4") == 6 * 3
        and count("ppo-heads", env_id="Walker2d-v4") == 8 * 3
    )
    assert count("ppo-heads", variant="released", env_id="Hopper-v4") == 0
    # TRPO with the whole-batch Fisher (the default) and with baselines' fifth of the batch
    assert count("trpo-acktr") == 3 * 2 * 3 and count("trpo-acktr", script="trpo", fvp_subsample=5) == 6
    assert count("unimodal-variants") == 3 * 2 * 3 and count("unimodal-variants", learn_tau=True) == 9
    assert count("ppo-humanoid", total_timesteps=1_000_000, env_id="Humanoid-v4") == 6 * 3
    assert count("humanoid-3m", total_timesteps=3_000_000) == 3 * 3
    assert count("inverted-pendulum") == 5 * 3 and {c.seed for c in cells if c.group == "inverted-pendulum"} == {
        4,
        5,
        6,
    }
    assert count("trpo-humanoid", total_timesteps=3_000_000) == 2 * 3
    assert count("discrete-gaussian") == (4 + 2) * 3 and count("discrete-gaussian", env_id="Humanoid-v4") == 6
    assert count("humanoid-10m", total_timesteps=10_000_000) == count("humanoidstandup", total_timesteps=1_000_000) == 6
    # the baseline groups: ours, ours with the library's value loss, the library; seeds 1-8 on Hopper
    assert count("baseline-hopper") == 3 * 8 and count("baseline-hopper", script="peer") == 8
    assert count("baseline-more") == 2 * 3 * 5 and count("baseline-more", library_value_loss=True) == 10
    short_groups = ("inverted-pendulum", "baseline-hopper", "baseline-more")
    assert {cell.seed for cell in cells if cell.group not in short_groups} == set(sweep.SEEDS) == {1, 2, 3}
    # 1 and 8 environments for two heads; the 1-env runs are those of ppo-heads
    assert count("ppo-num-envs") == 2 * 2 * 3 and count("ppo-num-envs", num_envs=8) == 6
    # the fixed-tau poisson run is in two groups and runs once, and so are the 1-env runs of ppo-num-envs
    # ... and the baseline groups' first three seeds of ours are the ppo-heads gaussian runs (6 more)
    assert len(unique) == len(cells) - 3 - 6 - 3 - 6


def test_command_continues_from_a_checkpoint(sandbox):
    cell = sweep.Cell("ppo-heads", "ppo", "Hopper-v4", "unimodal", 2, 300_000)
    command = cell.command()
    assert "--resume" not in command and "--save-model" in command
    assert command[command.index("--num-bins") + 1] == "11" and "poisson" in command
    checkpoint = sandbox / "runs" / cell.run_id / "checkpoint.pt"
    checkpoint.parent.mkdir(parents=True)
    checkpoint.write_bytes(b"")
    assert cell.command()[-2:] == ["--resume", str(checkpoint)]
    released = sweep.Cell("ppo-heads", "ppo", "Hopper-v4", "ordinal", 2, 300_000, variant="released")
    assert (
        released.run_id == "ppo__Hopper-v4__ordinal-released__K11__300000__s2"
        and released.label == "ordinal (released)"
    )
    assert released.command()[released.command().index("--ordinal-variant") + 1] == "released"
    eight = sweep.Cell("ppo-num-envs", "ppo", "Hopper-v4", "gaussian", 1, 300_000, num_envs=8)
    assert eight.run_id.endswith("__300000__E8__s1") and eight.label == "gaussian, 8 envs"
    assert eight.command()[eight.command().index("--num-envs") :][:4] == ["--num-envs", "8", "--num-steps", "256"]


def test_a_run_leaves_a_record_and_is_then_skipped(sandbox, monkeypatch):
    cell = sweep.Cell("test", "ppo", "InvertedPendulum-v4", "unimodal", 1, 2048)
    # two short iterations and a short final evaluation, through the command the sweep builds
    command = sweep.Cell.command
    monkeypatch.setattr(sweep.Cell, "command", lambda self: command(self) + ["--num-steps", "1024", "--final-eval-episodes", "2"])  # fmt: skip
    message = sweep.run_cell(cell)
    assert message.startswith("done"), message
    record = json.loads(sweep.record_path(cell).read_text())
    assert record["run_id"] == cell.run_id and record["cell"]["seed"] == 1
    assert record["final_eval_mean"] > 0 and record["steps_per_second"] > 0
    assert record["episodic_return"] and record["modal_mass"] and record["episode_length"], "no learning curve"
    assert [value for _, value in record["evaluations"][-20:]] == record["last_evaluations"]
    assert record["evaluations"][-1] == [2048, pytest.approx(record["final_eval_mean"])]  # the final one
    assert record["tau"] and record["std"] == []  # head/tau logged; head/std is the gaussian heads'
    assert "commit" in record  # the code it ran (empty outside a git checkout)
    assert 0 < record["final_head"]["head/modal_mass"] <= 1 and record["final_head"]["head/tau"] == 2.5
    assert (sandbox / "runs" / cell.run_id / "checkpoint.pt").exists()
    assert sweep.run_cell(cell).startswith("skip")


def test_an_unfinished_run_packed_here_continues_on_another_machine(sandbox, monkeypatch):
    cell = sweep.Cell("test", "ppo", "InvertedPendulum-v4", "gaussian", 1, 2048)
    command = sweep.Cell.command
    monkeypatch.setattr(sweep.Cell, "command", lambda self: command(self) + ["--num-steps", "1024", "--final-eval-episodes", "2"])  # fmt: skip
    # the first half of the run, stopped with its checkpoint at step 1024 and no record
    first_half = cell.command()
    first_half[first_half.index("--total-timesteps") + 1] = "1024"
    subprocess.run(first_half, cwd=ROOT, check=True, capture_output=True)
    sweep.pack_unfinished([cell])
    assert sweep.pack_path(cell).exists() and not sweep.record_path(cell).exists()
    shutil.rmtree(sandbox / "runs")  # another machine: only what is committed
    message = sweep.run_cell(cell)
    assert message.startswith("done"), message
    log = (sandbox / "runs" / f"{cell.run_id}.log").read_text()
    assert "resumed from" in log and "(step 1024)" in log, log
    record = json.loads(sweep.record_path(cell).read_text())
    assert min(step for step, _ in record["episodic_return"]) <= 1024, "the first half's logs were not carried"
    sweep.pack_unfinished([cell])
    assert not sweep.pack_path(cell).exists(), "a recorded run keeps its pack"


def test_the_peer_and_library_value_loss_cells():
    peer = sweep.Cell("baseline-hopper", "peer", "Hopper-v4", "gaussian", 4, 300_000)
    assert peer.command()[1].endswith("benchmarks/peer_ppo.py") and peer.label == "gaussian (library PPO)"
    assert "--seed" in peer.command() and "--save-model" not in peer.command()
    mse = sweep.Cell("baseline-hopper", "ppo", "Hopper-v4", "gaussian", 4, 300_000, library_value_loss=True)
    start = mse.command().index("--no-clip-vloss")
    assert mse.command()[start : start + 3] == ["--no-clip-vloss", "--vf-coef", "1.0"] and mse.run_id.endswith(
        "__mse__s4"
    )
    fifth = sweep.Cell("trpo-acktr", "trpo", "Hopper-v4", "gaussian", 1, 300_000, fvp_subsample=5)
    assert fifth.run_id == "trpo__Hopper-v4__gaussian__K11__300000__fvp5__s1"
    assert fifth.command()[fifth.command().index("--fvp-subsample") + 1] == "5"
    whole = sweep.Cell("trpo-acktr", "trpo", "Hopper-v4", "gaussian", 1, 300_000)  # the default: the records' ids
    assert whole.run_id == "trpo__Hopper-v4__gaussian__K11__300000__s1" and "--fvp-subsample" not in whole.command()


def test_runs_start_group_by_group_and_seed_major_within_a_group():
    cells = [cell for cell in sweep.grid() if cell.group in ("trpo-acktr", "humanoidstandup")]
    order = sweep.run_order(cells, ["humanoidstandup", "trpo-acktr"])
    groups = [cell.group for cell in order]
    assert groups == sorted(groups, key=["humanoidstandup", "trpo-acktr"].index)
    for group in ("humanoidstandup", "trpo-acktr"):
        seeds = [cell.seed for cell in order if cell.group == group]
        assert seeds == sorted(seeds) and len(set(seeds)) == 3


def test_cells_with_other_settings_run_them_and_name_them():
    cells = [cell for cell in sweep.grid() if cell.group == "humanoid-10m-released"]
    released = next(cell for cell in cells if cell.policy == "gaussian" and cell.seed == 1)
    default = sweep.Cell("humanoid-10m", "ppo", "Humanoid-v4", "gaussian", 1, 10_000_000)
    assert released.label == "gaussian, lr 1e-4 constant" and default.label == "gaussian"
    assert released.head == default.head == "gaussian"  # the same head: only the label names the settings
    assert released.run_id == "ppo__Humanoid-v4__gaussian__K11__10000000__lr1e-4_constant__s1"
    command = released.command()
    assert command[command.index("--learning-rate") + 1] == "1e-4" and "--no-anneal-lr" in command
    paper = next(cell for cell in sweep.grid() if cell.group == "humanoid-10m-paper")
    assert paper.command()[paper.command().index("--gamma") + 1] == "0.98" and "gamma 0.98" in paper.label


def test_the_floor_group_is_the_default_gaussian_with_the_measured_min_std_queued_after_the_10m_groups():
    cells = [cell for cell in sweep.grid() if cell.group == "gaussian-floor"]
    floor = sweep.FLOOR_SETTINGS[0][1]
    assert [cell.seed for cell in cells] == list(sweep.SEEDS) and 0 < float(floor) < 1
    assert cells[0].label == f"gaussian, min std {floor}"
    assert cells[0].run_id == f"ppo__Humanoid-v4__gaussian__K11__3000000__minstd{floor}__s1"
    command = cells[0].command()
    assert command[command.index("--min-std") + 1] == floor and "--learning-rate" not in command
    queue = [sweep.Args().groups.index(group) for group in ("humanoid-10m-released+humanoid-10m-paper",
                                                            "gaussian-floor", "acktr-paper")]  # fmt: skip
    assert queue == sorted(queue)


def test_the_selected_groups_come_group_by_group_and_an_unknown_one_is_an_error():
    cells = sweep.selected_cells(["humanoid-10m-released+humanoid-10m-paper", "trpo-acktr"])
    groups = list(dict.fromkeys(cell.group for cell in cells))
    assert groups == ["humanoid-10m-released", "humanoid-10m-paper", "trpo-acktr"] and len(cells) == 6 + 6 + 18
    with pytest.raises(SystemExit, match="unknown group"):
        sweep.selected_cells(["ppo-heads", "no-such-group"])


def test_groups_joined_by_a_plus_run_seed_major_together():
    cells = [cell for cell in sweep.grid() if cell.group.startswith("humanoid-10m-") or cell.group == "trpo-acktr"]
    order = sweep.run_order(cells, ["humanoid-10m-released+humanoid-10m-paper", "trpo-acktr"])
    first = order[:4]  # seed 1 of all four cells of the two groups, before any second seed
    assert {cell.seed for cell in first} == {1} and {cell.group for cell in first} == {"humanoid-10m-released",
                                                                                       "humanoid-10m-paper"}  # fmt: skip
    assert [cell.seed for cell in order[:12]] == [1] * 4 + [2] * 4 + [3] * 4
    assert {cell.group for cell in order[12:]} == {"trpo-acktr"}


def test_the_acktr_group_runs_every_k_of_the_paper_beside_the_gaussian():
    cells = [cell for cell in sweep.grid() if cell.group == "acktr-paper"]
    assert len(cells) == 3 * (1 + 3) * 3 + 2 * 3 and {cell.script for cell in cells} == {"acktr"}
    labels = {(cell.env_id, cell.label) for cell in cells}
    for env_id in ("Walker2d-v4", "HalfCheetah-v4", "Swimmer-v4"):
        assert {label for env, label in labels if env == env_id} == {
            "gaussian", "unimodal (poisson), K 9", "unimodal (poisson)", "unimodal (poisson), K 15"}  # fmt: skip
    nine = next(cell for cell in cells if cell.num_bins == 9)
    assert nine.command()[nine.command().index("--num-bins") + 1] == "9" and "__K9__" in nine.run_id


def test_a_run_stopped_before_its_first_checkpoint_starts_again_and_a_finished_one_is_only_recorded(
    sandbox, monkeypatch
):
    cell = sweep.Cell("test", "ppo", "InvertedPendulum-v4", "gaussian", 1, 2048)
    command = sweep.Cell.command
    monkeypatch.setattr(sweep.Cell, "command", lambda self: command(self) + ["--num-steps", "1024", "--final-eval-episodes", "2"])  # fmt: skip
    run_dir = sandbox / "runs" / cell.run_id
    run_dir.mkdir(parents=True)
    (run_dir / "events.out.tfevents.0.stale").write_bytes(b"")  # the logs of a run killed before it saved
    assert sweep.run_cell(cell).startswith("done")
    assert not (run_dir / "events.out.tfevents.0.stale").exists()
    # killed after the run finished, before its record was written: the next sweep only writes the record
    record = json.loads(sweep.record_path(cell).read_text())
    sweep.record_path(cell).unlink()
    log = (sandbox / "runs" / f"{cell.run_id}.log").read_text()
    assert sweep.run_cell(cell).startswith("done")
    assert (sandbox / "runs" / f"{cell.run_id}.log").read_text() == log, "it trained again"
    assert json.loads(sweep.record_path(cell).read_text())["final_eval_mean"] == record["final_eval_mean"]


def test_sigterm_to_a_sweep_stops_its_runs_at_a_checkpoint_and_starts_no_other(sandbox, monkeypatch):
    monkeypatch.setattr(sweep, "stopping", threading.Event())  # the module's own is left as it was
    cell = sweep.Cell("test", "ppo", "InvertedPendulum-v4", "gaussian", 1, 1_000_000)
    command = sweep.Cell.command
    monkeypatch.setattr(sweep.Cell, "command", lambda self: command(self) + ["--num-steps", "256"])
    messages = []
    worker = threading.Thread(target=lambda: messages.append(sweep.run_cell(cell)))
    worker.start()
    log = sandbox / "runs" / f"{cell.run_id}.log"
    deadline = time.time() + 120
    while not (log.exists() and "iter" in log.read_text()) and time.time() < deadline:
        time.sleep(0.2)
    sweep.stop_runs(signal.SIGTERM, None)  # what SLURM's warning or a plain kill delivers to the sweep
    worker.join(120)
    assert messages and messages[0].startswith("stopped"), (messages, log.read_text()[-1000:])
    assert (sandbox / "runs" / cell.run_id / "checkpoint.pt").exists()
    assert sweep.run_cell(replace(cell, seed=2)).startswith("not started")


def test_the_slurm_script_names_each_task_by_the_run_it_continues(sandbox, tmp_path):
    runs = [sweep.Cell("cluster-smoke", "ppo", "InvertedPendulum-v4", policy, 1, 81_920) for policy in ("gaussian", "unimodal")]  # fmt: skip
    (sandbox / "records").mkdir()
    sweep.record_path(runs[0]).write_text("{}")  # recorded: no task for it
    sweep.write_slurm(str(tmp_path / "smoke.sbatch"), runs, ["cluster-smoke"])
    script = (tmp_path / "smoke.sbatch").read_text()
    assert "#SBATCH --array=0-0" in script and f"runs=({runs[1].run_id})" in script
    assert '--run-id "${runs[$SLURM_ARRAY_TASK_ID]}"' in script
    # the warning before the time limit (USR1) requeues the task; SIGTERM (scancel, preemption) only stops the run
    assert "#SBATCH --signal=B:USR1@300" in script and "#SBATCH --requeue" in script
    assert "trap 'kill -TERM $!; wait $!' TERM" in script and "scontrol requeue" in script.split("' TERM")[1]
