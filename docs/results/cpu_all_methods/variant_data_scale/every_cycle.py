"""The paper protocol with the policy called every cycle and one step of each chunk
executed, instead of every 2 cycles and two steps (the paper's setting, which
`microhook evaluate` uses). A diagnostic, not a protocol: the scripted expert reacts
every cycle, so this tells how much of the policy's late switch to threading is the
call period.

Usage: python every_cycle.py RUN OUT [NEEDLE]; writes OUT/rollouts.json and summary.json.
"""

import json
import sys
import time
from pathlib import Path

from microhook.evaluate.rollout import RolloutConfig
from microhook.evaluate.runner import ControllerSpec, evaluate, summarise
from microhook.files import write_json_atomic


def main() -> None:
    run, out = sys.argv[1], Path(sys.argv[2])
    needle = sys.argv[3] if len(sys.argv) > 3 else "eval"
    out.mkdir(parents=True, exist_ok=True)
    config = RolloutConfig(needle=needle, executed_steps=1)
    start = time.perf_counter()
    rollouts = evaluate(ControllerSpec("policy", run, "best"), "paper", config, workers=1)
    summary = {
        "run": run,
        "protocol": "paper",
        "needle": needle,
        "executed_steps": 1,
        "wall_time_s": time.perf_counter() - start,
        "table": summarise(rollouts),
    }
    write_json_atomic(out / "rollouts.json", rollouts)
    write_json_atomic(out / "summary.json", summary)
    print(json.dumps(summary["table"]["overall"]))


if __name__ == "__main__":
    main()
