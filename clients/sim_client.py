#!/usr/bin/env python3
"""The PyBullet simulation client on the library's API: lockstep trials of one scenario.

cds serve --model out/demo/grasp_set.json --lockstep &
python clients/sim_client.py --scenario target_jump --trials 3
"""

import argparse

from cds_service.config import load_config
from cds_service.sim.client import SimClient
from cds_service.sim.scenarios import SCENARIOS, ScenarioRunner


def main(config, scenario: str = "reach", trials: int = 1, seed: int = 1000) -> list:
    """Run ``trials`` lockstep trials against the service ``config`` names; returns their results."""
    client = SimClient(config)
    try:
        client.wait_for_service(timeout_s=10.0)
        runner = ScenarioRunner(client, config.service.coupled)
        results = [runner.run(scenario, seed=seed + k) for k in range(trials)]
    finally:
        client.close()
    for r in results:
        print(f"{scenario} seed {r.seed}: {'grasped' if r.success else 'failed'} {r.note}".rstrip())
    return results


if __name__ == "__main__":
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--connect", default="tcp/127.0.0.1:7447", help="the service's endpoint")
    p.add_argument("--scenario", default="reach", choices=SCENARIOS)
    p.add_argument("--trials", type=int, default=1)
    args = p.parse_args()
    cfg = load_config(overrides={"zenoh.mode": "client", "zenoh.connect": [args.connect], "zenoh.listen": []})
    main(cfg, args.scenario, args.trials)
