"""The sweep's SLURM path on a real scheduler: a one-node SLURM started here, the array script of a
two-run group submitted to it, one task stopped as at its time limit and one requeued as a preempted
task would be, and both runs' records landing, each run continued from its checkpoint.

Needs slurmctld, slurmd and munged (Debian: apt-get install slurm-wlm munge) and root, as .ci/run
has them; skipped otherwise. Run with: python -m pytest -q -m cluster
"""

import os
import shutil
import socket
import subprocess
import sys
import textwrap
import time

import pytest
from conftest import ROOT

pytestmark = pytest.mark.cluster
GROUP = "cluster-smoke"  # two PPO runs on InvertedPendulum-v4 (benchmarks/sweep.py)


def wait_for(condition, timeout: float, what: str) -> None:
    deadline = time.time() + timeout
    while not condition():
        if time.time() > deadline:
            pytest.fail(f"timed out after {timeout:.0f} s waiting for {what}")
        time.sleep(0.5)


def output(*command: str) -> str:
    return subprocess.run(command, capture_output=True, text=True, check=True).stdout


@pytest.fixture(scope="module")
def slurm(tmp_path_factory):
    """A single-node SLURM (2 CPUs, no cgroups, no accounting) for this module, stopped after it."""
    missing = [name for name in ("slurmctld", "slurmd", "sbatch", "munged") if shutil.which(name) is None]
    if missing:
        pytest.skip(f"{', '.join(missing)} not installed (Debian: apt-get install slurm-wlm munge)")
    if os.geteuid() != 0:
        pytest.skip("the one-node SLURM here runs its daemons as root")
    folder = tmp_path_factory.mktemp("slurm")
    daemons = []
    if subprocess.run(["pgrep", "-x", "munged"], capture_output=True).returncode != 0:
        for path in ("/run/munge", "/var/log/munge", "/var/lib/munge", "/etc/munge"):
            os.makedirs(path, exist_ok=True)
            shutil.chown(path, "munge", "munge")
        subprocess.run(["runuser", "-u", "munge", "--", "munged"], check=True)
        daemons.append("munged")
    host = socket.gethostname().split(".")[0]
    (folder / "slurm.conf").write_text(
        textwrap.dedent(f"""\
        ClusterName=test
        SlurmctldHost={host}
        SlurmUser=root
        AuthType=auth/munge
        ProctrackType=proctrack/linuxproc
        TaskPlugin=task/none
        JobAcctGatherType=jobacct_gather/none
        SelectType=select/cons_tres
        SelectTypeParameters=CR_CPU
        ReturnToService=2
        StateSaveLocation={folder}/state
        SlurmdSpoolDir={folder}/spool
        SlurmctldPidFile={folder}/slurmctld.pid
        SlurmdPidFile={folder}/slurmd.pid
        SlurmctldLogFile={folder}/slurmctld.log
        SlurmdLogFile={folder}/slurmd.log
        NodeName={host} CPUs=2 State=UNKNOWN
        PartitionName=test Nodes={host} Default=YES MaxTime=INFINITE State=UP
        """)
    )
    os.environ["SLURM_CONF"] = str(folder / "slurm.conf")
    controller = subprocess.Popen(["slurmctld", "-D", "-c"])
    node = subprocess.Popen(["slurmd", "-D"])
    try:
        wait_for(lambda: output("sinfo", "-h", "-o", "%T").strip() == "idle", 60, "the node to be idle")
        yield folder
    finally:
        for process in (node, controller):
            process.terminate()
            process.wait(30)
        if daemons:
            subprocess.run(["pkill", "-x", "munged"])
        del os.environ["SLURM_CONF"]


def test_an_array_stopped_at_its_time_limit_and_preempted_still_lands_every_record(slurm, tmp_path):
    # a copy of the project without its records, so that the real ones are never touched
    files = output("git", "-C", str(ROOT), "ls-files", "--cached", "--others", "--exclude-standard").split("\n")
    for name in files:
        if name and not name.startswith(("benchmarks/records/", "benchmarks/unfinished/")) and (ROOT / name).exists():
            (tmp_path / name).parent.mkdir(parents=True, exist_ok=True)
            shutil.copy2(ROOT / name, tmp_path / name)
    sweep = [sys.executable, str(tmp_path / "benchmarks" / "sweep.py"), "--groups", GROUP]
    subprocess.run(sweep + ["--slurm", str(tmp_path / "smoke.sbatch")], cwd=tmp_path, check=True, capture_output=True)
    job = output("sbatch", "--parsable", str(tmp_path / "smoke.sbatch")).strip()
    run_ids = output(*sweep, "--list-runs").split()[2::3]
    runs = tmp_path / "benchmarks" / "runs"
    # each run is stopped after its first checkpoint (iteration 10 of 40): task 0 as SLURM's warning
    # before the time limit does (USR1 to the batch script, --signal), task 1 by a requeue (SIGTERM
    # to every process of the task, as a preemption)
    wait_for(lambda: all((runs / run_id / "checkpoint.pt").exists() for run_id in run_ids), 240, "both checkpoints")
    subprocess.run(["scancel", "--batch", "--signal=USR1", f"{job}_0"], check=True)
    subprocess.run(["scontrol", "requeue", f"{job}_1"], check=True)
    wait_for(lambda: not output("squeue", "-h", "-j", job).strip(), 480, "the array to finish")
    for run_id in run_ids:
        log = (runs / f"{run_id}.log").read_text()
        assert "resumed from" in log, f"{run_id} did not continue from its checkpoint:\n{log[-2000:]}"
        assert (tmp_path / "benchmarks" / "records" / f"{run_id}.json").exists(), log[-2000:]
    subprocess.run(sweep + ["--aggregate-only"], cwd=tmp_path, check=True, capture_output=True)
    results = (tmp_path / "benchmarks" / "RESULTS.md").read_text()
    for policy in ("gaussian", "unimodal (poisson)"):
        assert f"| ppo | InvertedPendulum-v4 | {policy} | " in results and results.count("| 81,920 | 1/1 |") == 2
