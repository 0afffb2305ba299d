"""`python -m pipelines.anatomy` (`make anatomy`): what the ego's test collisions were.

Thin on purpose: Hydra composes conf/anatomy.yaml against `AnatomyConfig`; everything else is
`lcbench.anatomy` (the colliding test laps of MLflow's FINISHED test runs driven again and each
collision classified), written to reports/collisions.md, collisions.csv and
figures/collisions.png. A learned run needs its policy in the store it is read from (the store
it was trained in): the others are listed as not replayed.

    python -m pipelines.anatomy [experiments=[claims]] [worlds=[no_yield]] [out_dir=/tmp/a]
        [earlier=reports/collisions.csv]   # keep the classified collisions of runs without policy
"""

from __future__ import annotations

import sys

import hydra
from omegaconf import DictConfig, OmegaConf

from lcbench import tracking
from lcbench.anatomy import AnatomyConfig, check_anatomy_config, collision_anatomy, write_anatomy
from pipelines._common import CONF_DIR, command, fail, precheck


def typed(cfg: DictConfig) -> AnatomyConfig:
    anatomy_cfg: AnatomyConfig = OmegaConf.to_object(cfg)
    check_anatomy_config(anatomy_cfg)
    return anatomy_cfg


@hydra.main(version_base="1.3", config_path=str(CONF_DIR), config_name="anatomy")
def _hydra_main(cfg: DictConfig) -> None:
    anatomy_cfg = typed(cfg)
    try:
        entries = collision_anatomy(anatomy_cfg)
    except tracking.TrackingError as exc:  # no store, or one that does not answer: bad input
        fail(exc)
    paths = write_anatomy(anatomy_cfg, entries)
    replayed = sum(len(e.contacts) for e in entries)
    total = sum(e.collisions for e in entries)
    carried = sum(len(e.contacts) for e in entries if e.carried)
    of_earlier = f" ({carried} carried from {anatomy_cfg.earlier})" if carried else ""
    print(
        f"{replayed} of {total} test collisions replayed and classified{of_earlier}: {paths['md']}"
    )


@command("lcbench-anatomy")
def main() -> None:
    precheck(sys.argv[1:], "anatomy", typed)
    _hydra_main()


if __name__ == "__main__":
    main()
