"""TorchRL loggers by name, for recipes and user loops."""

from __future__ import annotations

from pathlib import Path

__all__ = ["LOGGERS", "make_logger"]

LOGGERS = ("csv", "tensorboard", "wandb")


def make_logger(kind: str, log_dir: str | Path, exp_name: str, *, run_name: str | None = None):
    """TorchRL's ``CSVLogger``, ``TensorboardLogger`` or (offline) ``WandbLogger`` writing under ``log_dir``.

    A missing optional package (tensorboard, wandb) is a ``SystemExit`` that names it and the fallback.
    """
    if kind not in LOGGERS:
        raise ValueError(f"logger must be one of {', '.join(LOGGERS)}, got {kind!r}")
    from torchrl.record.loggers import CSVLogger

    if kind == "csv":
        return CSVLogger(exp_name=exp_name, log_dir=str(log_dir))
    try:
        if kind == "tensorboard":
            from torchrl.record.loggers import TensorboardLogger

            return TensorboardLogger(exp_name=exp_name, log_dir=str(log_dir))
        from torchrl.record.loggers import WandbLogger

        return WandbLogger(exp_name=run_name or exp_name, offline=True, save_dir=str(log_dir))
    except ImportError as exc:
        raise SystemExit(f"--logger {kind} needs its package ({exc}); install it or use --logger csv") from None
