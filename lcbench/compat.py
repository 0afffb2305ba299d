"""The few private parts of lcbench's dependencies that it relies on, in one place.

Each is used where the public API would cost what lcbench set out to save (a TensorDict index per
replay sample) or has no public form (the exception a failed Hydra job returned). They are
checked against the versions they were written for when this module is imported: outside the
pinned range, the import fails with one line naming the package, instead of a wrong result later.
"""

from __future__ import annotations

from importlib import metadata

# package -> (lowest version known to work, first version not checked)
PINNED = {
    "numpy": ("1.26", "3"),
    "torchrl": ("0.15", "0.16"),
    "tensordict": ("0.15", "0.16"),
    "hydra-core": ("1.3", "1.4"),
}


def _key(version: str) -> tuple[int, ...]:
    parts = []
    for part in version.split("+")[0].split("."):
        digits = "".join(ch for ch in part if ch.isdigit())
        if not digits:
            break
        parts.append(int(digits))
    return tuple(parts)


def check_versions() -> None:
    for package, (low, high) in PINNED.items():
        installed = metadata.version(package)
        if not _key(low) <= _key(installed) < _key(high):
            raise ImportError(
                f"lcbench.compat: {package} {installed} is outside the range lcbench's use of "
                f"its internals was written for (>={low},<{high}); install a version in it"
            )


check_versions()


def storage_tensordict(buffer):
    """The TensorDict a TorchRL `LazyTensorStorage` keeps its rows in, for gathering rows with
    `torch.index_select(..., out=...)` instead of indexing the storage per sample."""
    return buffer.storage._storage


def failed_job_exception(job_return) -> BaseException:
    """The exception a failed Hydra job raised (`JobReturn.return_value` re-raises it)."""
    return job_return._return_value


__all__ = ["PINNED", "check_versions", "failed_job_exception", "storage_tensordict"]
