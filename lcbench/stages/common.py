"""What both stages share: their result, and closing a run that stops on an error."""

from __future__ import annotations

from dataclasses import dataclass, field

from lcbench import tracking


@dataclass
class StageResult:
    run_id: str | None
    status: str  # "finished", "skipped" (found finished), "not_applicable"
    records: list[dict] = field(default_factory=list)
    summary: dict = field(default_factory=dict)
    timing: dict = field(default_factory=dict)


def close_on_error(run: tracking.Run, exc: BaseException) -> None:
    """Mark a run that stops on an error, if the store still answers (the error matters more)."""
    try:
        run.finish("KILLED" if isinstance(exc, KeyboardInterrupt) else "FAILED")
    except Exception:
        pass
