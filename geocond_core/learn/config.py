"""The learning layer's names and settings, importable without torch, numba or scipy.

What the ``geocond`` parsers show before any command runs (so that ``geocond --help`` loads no
model code): the column names of the conditioning vector ``phi`` and of the pose encoding
``psi``, the teachers, the training hyper-parameters and the shipped default checkpoint.
:mod:`geocond_core.learn.features`, :mod:`~geocond_core.learn.head` and
:mod:`~geocond_core.learn.train` re-export them.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from geocond_core.errors import InputError

__all__ = ["DEFAULT_MODEL", "FEATURE_NAMES", "PSI_NAMES", "TEACHERS", "TrainConfig"]

FEATURE_NAMES: tuple[str, ...] = (
    "parallax",
    "covisibility",
    "baseline",
    "rel_rotation",
    "head_corr_rot",
    "head_corr_trans",
    "native_conf",
)
"""Order of the columns of ``phi`` (paper Eq. 4; :func:`geocond_core.learn.features.conditioning_features`)."""

PSI_NAMES: tuple[str, ...] = ("qx", "qy", "qz", "qw", "tx", "ty", "tz")
"""Order of the columns of :func:`geocond_core.learn.features.pose_encoding`."""

TEACHERS: tuple[str, ...] = ("orbit", "gt", "gt-fail", "cycle")
"""Uncertainty targets of :func:`geocond_core.learn.train.teacher_target`."""

#: The shipped default head (the one ``geocond eval`` and the predictor node load when given none):
#: trained on real photographs and rendered scenes, chosen on validation scenes (README, "Real photos").
DEFAULT_MODEL: Path = Path(__file__).resolve().parents[1] / "models" / "geocond_real.pt"


@dataclass(frozen=True)
class TrainConfig:
    """Hyper-parameters of :func:`geocond_core.learn.train.train_head`; defaults are the ones the
    shipped checkpoint uses."""

    teacher: str = "orbit"
    residual: bool = False
    seed: int = 0
    hidden: int = 128
    dropout: float = 0.1
    lr: float = 2e-3
    weight_decay: float = 1e-4
    batch_size: int = 256
    max_epochs: int = 400
    patience: int = 40
    tau_deg: float = 30.0
    #: "geocond" (the paper's losses) or "nll" (heteroscedastic Gaussian-NLL baseline).
    objective: str = "geocond"
    #: feature names whose input is removed (ablation): their standardised value is always 0.
    drop_features: tuple[str, ...] = ()

    def __post_init__(self) -> None:
        """Refuse values training cannot run with (:class:`~geocond_core.errors.InputError` naming the field)."""
        for name, ok, want in (
                ("hidden", self.hidden >= 1, "at least 1"), ("dropout", 0.0 <= self.dropout < 1.0, "in [0, 1)"),
                ("lr", self.lr > 0, "positive"), ("weight_decay", self.weight_decay >= 0, "non-negative"),
                ("batch_size", self.batch_size >= 1, "at least 1"), ("max_epochs", self.max_epochs >= 1, "at least 1"),
                ("patience", self.patience >= 1, "at least 1"), ("tau_deg", self.tau_deg > 0, "positive")):
            if not ok:  # (NaN compares false: refused too)
                raise InputError(f"TrainConfig.{name}: expected {want}, got {getattr(self, name)!r}")
