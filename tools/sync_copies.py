"""Copy the shared blocks of ppo_unimodal.py into the other scripts.

Each training script stands alone, so three blocks live in all three: the policy heads (with
Agent), the on-policy core (environments, normalization, the rollout, GAE, evaluation) and the
plumbing (argument checks, run folder, checkpoints and resume, signals, summary, main).
ppo_unimodal.py holds the reference copy: edit it there, then run this to update the others.
tests/test_copies.py fails while any copy differs.

Usage:
    python tools/sync_copies.py           # rewrite the copies
    python tools/sync_copies.py --check   # only report which copies differ (exit 1 if any)
"""

import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
REFERENCE = "ppo_unimodal"
# block name -> (first line of its banner text, text of its end line), and where it is copied
BLOCKS = {
    "policy heads": ("# Policy heads. This block", "end of policy heads"),
    "on-policy core": ("# The on-policy core:", "end of on-policy core"),
    "plumbing": ("# Plumbing:", "end of plumbing"),
}
COPIES = {name: ["trpo_unimodal", "acktr_unimodal"] for name in BLOCKS}


def block_span(lines: list[str], name: str) -> tuple[int, int]:
    """Line indices [start, end) of the block: the banner line above its first line through its end line."""
    first, last = BLOCKS[name]
    starts = [i for i, line in enumerate(lines) if line.startswith(first)]
    ends = [i for i, line in enumerate(lines) if line.startswith("# ====") and last in line]
    if len(starts) != 1 or len(ends) != 1:
        raise ValueError(f"the markers of the {name} block are missing or repeated")
    return starts[0] - 1, ends[0] + 1


def block(module: str, name: str) -> str:
    lines = (ROOT / f"{module}.py").read_text().splitlines()
    start, end = block_span(lines, name)
    return "\n".join(lines[start:end])


def main() -> None:
    check = "--check" in sys.argv[1:]
    differing = []
    for name, modules in COPIES.items():
        reference = block(REFERENCE, name)
        for module in modules:
            if block(module, name) == reference:
                continue
            differing.append(f"{module}.py ({name})")
            if not check:
                path = ROOT / f"{module}.py"
                lines = path.read_text().splitlines()
                start, end = block_span(lines, name)
                path.write_text("\n".join(lines[:start] + reference.splitlines() + lines[end:]) + "\n")
    verb = "differ" if check else "updated"
    print(f"{verb}: {', '.join(differing)}" if differing else "all copies identical")
    sys.exit(1 if check and differing else 0)


if __name__ == "__main__":
    main()
