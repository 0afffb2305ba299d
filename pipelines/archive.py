"""`python -m pipelines.archive action=export|import`: finished runs to files and back.

`export` writes every FINISHED train and test run of the store that `dir` lacks (one gzipped
JSON file per run, `lcbench.tracking.archive`), for committing; `import` recreates the archived
runs a store lacks, so the report reads them and sweeps skip them (`make reproduce` imports the
committed archive first).
"""

from __future__ import annotations

import sys
from pathlib import Path

import hydra
from omegaconf import DictConfig, OmegaConf

from lcbench import tracking
from lcbench.errors import ConfigError
from lcbench.tracking.archive import ArchiveConfig, export_runs, import_runs
from pipelines._common import CONF_DIR, command, fail, precheck

ACTIONS = ("export", "import")


def typed(cfg: DictConfig) -> ArchiveConfig:
    archive_cfg: ArchiveConfig = OmegaConf.to_object(cfg)
    if archive_cfg.action not in ACTIONS:
        raise ConfigError(f"action={archive_cfg.action!r}: expected one of {', '.join(ACTIONS)}")
    folder = archive_dir(archive_cfg)
    if folder.exists() and not folder.is_dir():
        raise ConfigError(f"dir={archive_cfg.dir!r}: is a file, not a folder")
    if archive_cfg.action == "import" and not folder.is_dir():
        raise ConfigError(f"dir={archive_cfg.dir!r}: no archive there")
    return archive_cfg


def archive_dir(cfg: ArchiveConfig) -> Path:
    folder = Path(cfg.dir).expanduser()
    return folder if folder.is_absolute() else tracking.PROJECT_DIR / folder


def run(cfg: ArchiveConfig) -> list:
    uri = tracking.resolve_tracking_uri(cfg.tracking_uri)
    client = tracking.connect(uri)
    folder = archive_dir(cfg)
    if cfg.action == "export":
        done = export_runs(client, cfg.experiment, folder, cfg.lcbench_experiments)
        print(f"exported {len(done)} new run(s) to {folder}")
    else:
        done = import_runs(client, uri, cfg.experiment, folder)
        print(f"imported {len(done)} run(s) from {folder} the store did not hold")
    return done


@hydra.main(version_base="1.3", config_path=str(CONF_DIR), config_name="archive")
def _hydra_main(cfg: DictConfig) -> None:
    try:
        run(typed(cfg))
    except (tracking.TrackingError, ConfigError) as exc:
        fail(exc)


@command("lcbench-archive")
def main() -> None:
    precheck(sys.argv[1:], "archive", typed)
    _hydra_main()


if __name__ == "__main__":
    main()
