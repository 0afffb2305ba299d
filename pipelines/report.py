"""`python -m pipelines.report`: regenerate the paper's table, figures and page from MLflow.

Thin on purpose: Hydra composes conf/report.yaml against `ReportConfig`, and everything else is
`lcbench.report.build.build_report`.
"""

from __future__ import annotations

import logging
import sys

import hydra
from omegaconf import DictConfig, OmegaConf

from lcbench import tracking
from lcbench.report.build import ReportConfig, build_report, check_report_config
from pipelines._common import CONF_DIR, command, fail, precheck

log = logging.getLogger("lcbench.report")


def typed(cfg: DictConfig) -> ReportConfig:
    """The report's config as `ReportConfig`, checked (ConfigError names the key)."""
    report_cfg: ReportConfig = OmegaConf.to_object(cfg)
    check_report_config(report_cfg)
    return report_cfg


@hydra.main(version_base="1.3", config_path=str(CONF_DIR), config_name="report")
def _hydra_main(cfg: DictConfig) -> None:
    try:
        result = build_report(typed(cfg))
    except tracking.TrackingError as exc:  # no store, or one that does not answer: bad input
        fail(exc)
    except Exception as exc:  # one clear line for the user, the traceback in the debug log
        log.debug("report failed", exc_info=True)
        print(f"lcbench-report: failed: {type(exc).__name__}: {exc}", file=sys.stderr)
        sys.exit(1)
    print(result.comparison.line)
    if result.report_run_id:
        print(f"logged to MLflow run {result.report_run_id} at {result.data.tracking_uri}")


@command("lcbench-report")
def main() -> None:
    precheck(sys.argv[1:], "report", typed)
    _hydra_main()


if __name__ == "__main__":
    main()
