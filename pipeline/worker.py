"""``python -m pipeline.worker -m plan=PLAN.json part=0,1,...``: the jobs of one wave of the graph.

`pipeline.graph.run` writes a wave's plan (its nodes and how they are dealt into parts) and
launches this app as a Hydra multirun on the chosen launcher, one job per part. A job computes
its part through the cache (`pipeline.graph.run_part`), exactly as the in-process runner does.
Users do not call this directly.
"""

# (python -m pipeline.* imports the package pipeline first: one BLAS thread, before numpy)

import json

import hydra
from omegaconf import DictConfig

from pipeline.paths import CONF_DIR


@hydra.main(version_base="1.3", config_path=str(CONF_DIR), config_name="worker")
def main(cfg: DictConfig) -> None:
    from pipeline.graph import run_part

    with open(str(cfg.plan)) as f:
        doc = json.load(f)
    counter = run_part(doc, int(cfg.part))
    print(f"part {int(cfg.part)}: {counter.computed} stage(s) computed, {counter.cached} found", flush=True)


if __name__ == "__main__":
    main()
