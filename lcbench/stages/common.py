"""What both stages share: their result, and closing a run that stops on an error."""

from __future__ import annotations

import logging
from dataclasses import dataclass, field

from lcbench import tracking
from lcbench.names import GIT_COMMIT_TAG

log = logging.getLogger(__name__)


@dataclass
class StageResult:
    run_id: str | None
    # "finished", "skipped" (found finished), "copied" (from a run with the same rewards,
    # `lcbench.stages.train`), "not_applicable", "not_started"
    status: str
    records: list[dict] = field(default_factory=list)
    summary: dict = field(default_factory=dict)
    timing: dict = field(default_factory=dict)
    reason: str = ""  # why a run was "not_started" (driven elsewhere, no usable checkpoint),
    # or where a "copied" one came from


def close_on_error(run: tracking.Run, exc: BaseException) -> None:
    """Mark a run that stops on an error, if the store still answers (the error matters more)."""
    try:
        run.finish("KILLED" if isinstance(exc, KeyboardInterrupt) else "FAILED")
    except Exception:
        pass


def note_reuse(run, stage: str) -> None:
    """One line when a finished run made at another commit is reused (its hash, so its config
    and semantics versions, match; the code around them may differ)."""
    made_at = run.data.tags.get(GIT_COMMIT_TAG)
    now = tracking.current_commit()
    if made_at and made_at != now:
        log.info(
            "%s run %s was made at commit %s, the checkout is at %s; same config and semantics"
            " versions: reused",
            stage,
            run.info.run_id,
            made_at[:12],
            now[:12],
        )
