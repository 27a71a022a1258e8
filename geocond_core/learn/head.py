"""The GeoCond head: a small MLP from conditioning features to (u, g, r) per pair (paper Sec. 3.5).

Input per pair: the standardised conditioning vector ``phi`` (7, :data:`features.FEATURE_NAMES`)
concatenated with the pose encoding ``psi = (q, t_hat)`` (7, :data:`features.PSI_NAMES`).
A shared trunk (Linear -> LayerNorm -> GELU -> Dropout, twice) feeds three outputs:

* ``u``: pose-level uncertainty (unbounded; trained on ``log(1 + target)`` for continuous
  teachers, or a logit of failure for binary labels) — higher means less reliable;
* ``g = sigmoid(.)``: refinement gate, the predicted probability that bundle adjustment lowers
  the pose error of this pair;
* ``r``: optional SE(3) residual ``(q (4, normalised), t direction (3, normalised))``.

With the default width 128 the head has 20,105 parameters. A checkpoint is one file
(``torch.save`` of plain tensors and Python scalars, loaded with ``weights_only=True``) holding
the weights, the feature names and order, the standardisation statistics, the backbone it was
trained for, the teacher, a training-data description, the seed, metrics, an optional
calibration, the gate threshold (chosen on the validation split by ``geocond train``; 0.5 in
files written before it existed), and a format version. :func:`load_checkpoint` refuses a file
of another format or version, a feature order that differs from the one asked for, or a corrupt
file, with a :class:`CheckpointError` naming the problem.
"""

from __future__ import annotations

import hashlib
import io
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Mapping, Sequence

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from geocond_core.errors import GeoCondError, limits as current_limits
from geocond_core.learn.config import DEFAULT_MODEL, FEATURE_NAMES, PSI_NAMES

__all__ = [
    "DEFAULT_MODEL",
    "CHECKPOINT_FORMAT",
    "CHECKPOINT_VERSION",
    "CheckpointError",
    "INPUT_CLIP",
    "GeoCondHead",
    "GeoCondModel",
    "HeadOutput",
    "load_checkpoint",
    "save_checkpoint",
]

CHECKPOINT_FORMAT = "geocond-head"
CHECKPOINT_VERSION = 1
INPUT_CLIP: float = 1e4
"""Standardised head inputs are clipped to ``[-INPUT_CLIP, INPUT_CLIP]`` standard deviations.

Real features lie within tens of standard deviations of the training data. A finite but absurd
value -- e.g. a baseline of 1e29 from depths of 1e-30 -- would overflow the float32 trunk
(LayerNorm squares ~1e29) and give NaN outputs; saturated, the pair reads as "further out than
anything seen in training" and the outputs stay finite. Values inside the range are untouched
(bit for bit)."""


class CheckpointError(GeoCondError, ValueError):
    """A checkpoint that cannot be used: corrupt, of another format/version, or mismatched."""


class GeoCondHead(nn.Module):
    """Shared-trunk MLP: ``(*, D_in)`` standardised inputs -> ``(u (*,), g_logit (*,), r (*, 7))``."""

    def __init__(self, in_dim: int = len(FEATURE_NAMES) + len(PSI_NAMES), hidden: int = 128,
                 dropout: float = 0.1) -> None:
        super().__init__()
        self.in_dim, self.hidden, self.dropout = in_dim, hidden, dropout
        self.trunk = nn.Sequential(
            nn.Linear(in_dim, hidden), nn.LayerNorm(hidden), nn.GELU(), nn.Dropout(dropout),
            nn.Linear(hidden, hidden), nn.LayerNorm(hidden), nn.GELU(), nn.Dropout(dropout),
        )
        self.u = nn.Linear(hidden, 1)
        self.g = nn.Linear(hidden, 1)
        self.r = nn.Linear(hidden, 7)

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        if x.shape[-1] != self.in_dim:
            raise ValueError(f"x: expected last dimension {self.in_dim}, got {tuple(x.shape)}")
        h = self.trunk(x)
        return self.u(h).squeeze(-1), self.g(h).squeeze(-1), self.r(h)

    def forward_eval(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """:meth:`forward` in eval mode through the layers' functional forms: the same kernels on the
        same parameters, so bit-identical outputs, without the per-module call overhead (about a
        third of a 10-pair forward); ``Dropout`` is the identity in eval mode. Any other layer type
        is called as a module (in whatever mode the head is in)."""
        if x.shape[-1] != self.in_dim:
            raise ValueError(f"x: expected last dimension {self.in_dim}, got {tuple(x.shape)}")
        h = x
        for m in self.trunk:
            kind = type(m)
            if kind is nn.Linear:
                h = F.linear(h, m.weight, m.bias)
            elif kind is nn.LayerNorm:
                h = F.layer_norm(h, m.normalized_shape, m.weight, m.bias, m.eps)
            elif kind is nn.GELU:
                h = F.gelu(h, approximate=m.approximate)
            elif kind is not nn.Dropout:
                h = m(h)
        return (F.linear(h, self.u.weight, self.u.bias).squeeze(-1), F.linear(h, self.g.weight, self.g.bias).squeeze(-1),
                F.linear(h, self.r.weight, self.r.bias))


@dataclass(frozen=True)
class HeadOutput:
    """Per-pair outputs, all numpy ``(P,)`` except ``residual`` ``(P, 7)`` (q xyzw unit, t unit)."""

    uncertainty: np.ndarray
    gate: np.ndarray
    residual: np.ndarray


@dataclass
class GeoCondModel:
    """A trained head with everything needed to apply it: standardisation and provenance.

    ``mean``/``std`` standardise the concatenated ``[phi, psi]`` inputs ``(D_in,)``.
    ``calibration`` (optional) holds Platt parameters ``{"a", "b", "tau_deg"}`` mapping ``u`` to
    ``P(e > tau)``.
    """

    head: GeoCondHead
    mean: np.ndarray
    std: np.ndarray
    feature_names: tuple[str, ...] = FEATURE_NAMES
    psi_names: tuple[str, ...] = PSI_NAMES
    backbone: str = "unknown"
    teacher: str = "unknown"
    residual: bool = False
    seed: int = 0
    data: Mapping[str, Any] = field(default_factory=dict)
    metrics: Mapping[str, Any] = field(default_factory=dict)
    #: REFINE when ``g >= gate_threshold``: the decision threshold of this head's gate, in [0, 1].
    gate_threshold: float = 0.5
    calibration: Mapping[str, float] | None = None

    def inputs(self, phi: np.ndarray, psi: np.ndarray) -> torch.Tensor:
        """Standardised float32 input tensor ``(P, D_in)`` from ``phi (P, 7)`` and ``psi (P, 7)``.

        Raises ``ValueError`` naming the columns for non-finite (NaN / inf) inputs; finite ones
        are standardised and clipped to ``+-INPUT_CLIP`` (see :data:`INPUT_CLIP`)."""
        phi = np.asarray(phi, dtype=np.float64)
        psi = np.asarray(psi, dtype=np.float64)
        if phi.ndim != 2 or phi.shape[1] != len(self.feature_names):
            raise ValueError(f"phi: expected shape (P, {len(self.feature_names)}), got {phi.shape}")
        if psi.shape != (phi.shape[0], len(self.psi_names)):
            raise ValueError(f"psi: expected shape ({phi.shape[0]}, {len(self.psi_names)}), got {psi.shape}")
        x = np.concatenate([phi, psi], axis=1)
        if not np.isfinite(x).all():
            bad = sorted({(self.feature_names + self.psi_names)[c] for c in np.nonzero(~np.isfinite(x))[1]})
            raise ValueError(f"non-finite head inputs in {bad}")
        z = np.minimum(np.maximum((x - self.mean) / self.std, -INPUT_CLIP), INPUT_CLIP)  # np.clip costs 3x
        return torch.from_numpy(z.astype(np.float32))

    def predict(self, phi: np.ndarray, psi: np.ndarray) -> HeadOutput:
        """Deterministic (eval-mode) ``u``, ``g`` and normalised residual for ``P`` pairs.

        Runs on one torch thread, so results are bit-identical whatever the process's thread
        setting (a multi-threaded matmul may sum in another order); for ~20k parameters threads
        only add overhead anyway. Under ``torch.inference_mode`` through
        :meth:`GeoCondHead.forward_eval` (bit-identical to the module forward).
        """
        if self.head.training:  # eval() walks every module (25 us of a 0.2 ms budget): only when needed
            self.head.eval()
        threads = torch.get_num_threads()
        if threads != 1:
            torch.set_num_threads(1)
        try:
            with torch.inference_mode():
                u, g_logit, r = self.head.forward_eval(self.inputs(phi, psi))
                g = torch.sigmoid(g_logit)
        finally:
            if threads != 1:
                torch.set_num_threads(threads)
        g = g.double().numpy()
        u, g_logit, r = u.double().numpy(), g_logit.numpy(), r.double().numpy()
        if not np.isfinite(u.sum() + g_logit.sum() + r.sum()):  # one cheap check: NaN / inf propagate
            raise ValueError("head: non-finite outputs for finite inputs (corrupt weights?)")
        q = r[:, :4] / np.maximum(np.linalg.norm(r[:, :4], axis=1, keepdims=True), 1e-12)
        t = r[:, 4:] / np.maximum(np.linalg.norm(r[:, 4:], axis=1, keepdims=True), 1e-12)
        return HeadOutput(u, g, np.concatenate([q, t], axis=1))

    def failure_probability(self, u: np.ndarray) -> np.ndarray:
        """Calibrated ``P(e > tau)`` from ``u`` ``(P,)``; raises if the model has no calibration."""
        if not self.calibration:
            raise ValueError("this checkpoint has no calibration (fit one with `geocond calibrate`)")
        a, b = float(self.calibration["a"]), float(self.calibration["b"])
        return 1.0 / (1.0 + np.exp(-(a * np.asarray(u, dtype=np.float64) + b)))

    @property
    def model_id(self) -> str:
        """``teacher/backbone@<12 hex of the weights' sha256>``: names a checkpoint's content."""
        h = hashlib.sha256()
        for k, v in sorted(self.head.state_dict().items()):
            h.update(k.encode())
            h.update(v.detach().cpu().numpy().tobytes())
        return f"geocond-{self.teacher}-{self.backbone}@{h.hexdigest()[:12]}"

    def num_parameters(self) -> int:
        return sum(p.numel() for p in self.head.parameters())


def _payload(model: GeoCondModel) -> dict[str, Any]:
    return {
        "format": CHECKPOINT_FORMAT,
        "format_version": CHECKPOINT_VERSION,
        "feature_names": list(model.feature_names),
        "psi_names": list(model.psi_names),
        "mean": torch.from_numpy(np.asarray(model.mean, dtype=np.float64).copy()),
        "std": torch.from_numpy(np.asarray(model.std, dtype=np.float64).copy()),
        "config": {"in_dim": model.head.in_dim, "hidden": model.head.hidden, "dropout": model.head.dropout},
        "state_dict": {k: v.detach().clone() for k, v in model.head.state_dict().items()},
        "backbone": model.backbone,
        "teacher": model.teacher,
        "residual": bool(model.residual),
        "seed": int(model.seed),
        "data": dict(model.data),
        "metrics": dict(model.metrics),
        "calibration": dict(model.calibration) if model.calibration else None,
        "gate_threshold": float(model.gate_threshold),
    }


def save_checkpoint(model: GeoCondModel, path: str | Path) -> Path:
    """Write ``model`` to ``path`` atomically (temp file + rename); returns the path."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    buf = io.BytesIO()
    torch.save(_payload(model), buf)
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_bytes(buf.getvalue())
    tmp.replace(path)
    return path


#: Bounds on a checkpoint's architecture fields, checked before the head is built (a forged
#: ``hidden = 2e8`` would otherwise allocate gigabytes under ``weights_only`` loading).
MAX_HIDDEN = 4096
#: Largest checkpoint file read (the shipped heads are ~100 KB); ``GEOCOND_MAX_FILE_BYTES`` lowers
#: or raises the general file limit, this one never exceeds it.
MAX_CHECKPOINT_BYTES = 64 * 2**20


def _field(ckpt: Mapping[str, Any], path: Path, key: str, kind: type | tuple[type, ...], what: str) -> Any:
    if key not in ckpt:
        raise CheckpointError(f"{path}: not a GeoCond checkpoint: field {key!r} is missing")
    value = ckpt[key]
    if not isinstance(value, kind) or isinstance(value, bool):
        raise CheckpointError(f"{path}: field {key!r} must be {what}, got {type(value).__name__}")
    return value


def _finite_array(value: Any, path: Path, name: str, shape: tuple[int, ...] | None) -> np.ndarray:
    """A stored tensor as float64 numpy, finite and of ``shape``; else :class:`CheckpointError`."""
    if not isinstance(value, torch.Tensor):
        raise CheckpointError(f"{path}: {name} must be a tensor, got {type(value).__name__}")
    if not (value.dtype.is_floating_point or value.dtype in (torch.int64, torch.int32)):
        raise CheckpointError(f"{path}: {name} has dtype {value.dtype}, expected a real floating-point tensor")
    if shape is not None and tuple(value.shape) != shape:
        raise CheckpointError(f"{path}: {name} has shape {tuple(value.shape)}, expected {shape}")
    a = value.detach().to(torch.float64).numpy()
    bad = int(a.size - np.isfinite(a).sum())
    if bad:
        raise CheckpointError(f"{path}: {name} holds {bad} non-finite value{'s' if bad > 1 else ''} (NaN / inf): "
                              "the checkpoint is corrupt")
    return a


def _finite_number(value: Any, path: Path, name: str) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not np.isfinite(float(value)):
        raise CheckpointError(f"{path}: {name} must be a finite number, got {value!r}")
    return float(value)


def load_checkpoint(path: str | Path, feature_names: Sequence[str] | None = FEATURE_NAMES,
                    backbone: str | None = None) -> GeoCondModel:
    """Load a checkpoint; ``feature_names`` (default: this library's order) must match exactly.

    Pass ``feature_names=None`` to accept any order (inspection only). ``backbone``, when given,
    must equal the checkpoint's backbone. Raises :class:`CheckpointError` on any mismatch and
    :class:`FileNotFoundError` for a missing file.

    Before anything is built, the file size is bounded (:data:`MAX_CHECKPOINT_BYTES`), it must be
    a torch zip archive, and every field is checked: types, the architecture (``in_dim`` equal to
    the feature + pose-encoding count, ``1 <= hidden <=`` :data:`MAX_HIDDEN`, ``0 <= dropout < 1``),
    every stored array finite with the shape the architecture implies (weights, standardisation
    ``mean`` / ``std`` with ``std > 0``), and the calibration and gate threshold finite and in range.
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"checkpoint not found: {path}")
    size = path.stat().st_size
    cap = min(MAX_CHECKPOINT_BYTES, current_limits().max_file_bytes)
    if size > cap:
        raise CheckpointError(f"{path}: {size} bytes is larger than any GeoCond checkpoint (limit {cap} bytes)")
    import zipfile

    if not zipfile.is_zipfile(path):
        raise CheckpointError(f"{path}: not a readable GeoCond checkpoint (not a torch zip archive: truncated, or "
                              "another kind of file)")
    try:
        ckpt = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # noqa: BLE001 - torch raises many types for corrupt files
        first = " ".join(str(exc).split())[:200]
        raise CheckpointError(f"{path}: not a readable GeoCond checkpoint ({type(exc).__name__}: {first})") from None
    if not isinstance(ckpt, dict) or ckpt.get("format") != CHECKPOINT_FORMAT:
        raise CheckpointError(f"{path}: not a GeoCond head checkpoint (format {ckpt.get('format') if isinstance(ckpt, dict) else type(ckpt).__name__!r})")
    if ckpt.get("format_version") != CHECKPOINT_VERSION:
        raise CheckpointError(f"{path}: checkpoint format version {ckpt.get('format_version')} is not supported "
                              f"(this library reads version {CHECKPOINT_VERSION})")
    names = tuple(_field(ckpt, path, "feature_names", (list, tuple), "a list of names"))
    psi_names = tuple(_field(ckpt, path, "psi_names", (list, tuple), "a list of names"))
    if not all(isinstance(n, str) for n in names + psi_names):
        raise CheckpointError(f"{path}: feature_names / psi_names must hold strings")
    if feature_names is not None and names != tuple(feature_names):
        raise CheckpointError(f"{path}: feature order {list(names)} does not match the expected {list(feature_names)}")
    if psi_names != PSI_NAMES:
        raise CheckpointError(f"{path}: pose encoding {list(psi_names)} does not match {list(PSI_NAMES)}")
    ckpt_backbone = _field(ckpt, path, "backbone", str, "a string")
    if backbone is not None and ckpt_backbone != backbone:
        raise CheckpointError(f"{path}: trained for backbone {ckpt_backbone!r}, not {backbone!r}")
    teacher = _field(ckpt, path, "teacher", str, "a string")
    cfg = _field(ckpt, path, "config", dict, "a dict")
    in_dim, hidden, dropout = cfg.get("in_dim"), cfg.get("hidden"), cfg.get("dropout")
    if isinstance(in_dim, bool) or not isinstance(in_dim, int) or in_dim != len(names) + len(psi_names):
        raise CheckpointError(f"{path}: config.in_dim must be {len(names) + len(psi_names)} (features + pose "
                              f"encoding), got {in_dim!r}")
    if isinstance(hidden, bool) or not isinstance(hidden, int) or not 1 <= hidden <= MAX_HIDDEN:
        raise CheckpointError(f"{path}: config.hidden must be an integer in [1, {MAX_HIDDEN}], got {hidden!r}")
    if isinstance(dropout, bool) or not isinstance(dropout, (int, float)) or not 0.0 <= float(dropout) < 1.0:
        raise CheckpointError(f"{path}: config.dropout must be a number in [0, 1), got {dropout!r}")
    state = _field(ckpt, path, "state_dict", dict, "a dict of tensors")
    head = GeoCondHead(in_dim, hidden, float(dropout))
    expected = head.state_dict()
    if set(state) != set(expected):
        missing, extra = sorted(set(expected) - set(state)), sorted(set(state) - set(expected))
        raise CheckpointError(f"{path}: weights do not fit the head architecture (missing {missing}, "
                              f"unexpected {extra})")
    for key, ref in expected.items():
        if isinstance(state[key], torch.Tensor) and tuple(state[key].shape) != tuple(ref.shape):
            raise CheckpointError(f"{path}: weights do not fit the head architecture ({key} has shape "
                                  f"{tuple(state[key].shape)}, config implies {tuple(ref.shape)})")
        _finite_array(state[key], path, f"weights {key}", tuple(ref.shape))
    try:
        head.load_state_dict(state)
    except Exception as exc:  # noqa: BLE001
        raise CheckpointError(f"{path}: weights do not fit the head architecture ({exc})") from exc
    mean = _finite_array(ckpt.get("mean"), path, "standardisation mean", (head.in_dim,))
    std = _finite_array(ckpt.get("std"), path, "standardisation std", (head.in_dim,))
    if not (std > 0).all():
        raise CheckpointError(f"{path}: standardisation std must be > 0 (got {int((std <= 0).sum())} values <= 0)")
    gate_threshold = _finite_number(ckpt.get("gate_threshold", 0.5), path, "gate_threshold")
    if not 0.0 <= gate_threshold <= 1.0:
        raise CheckpointError(f"{path}: gate threshold {gate_threshold} outside [0, 1]")
    calibration = ckpt.get("calibration")
    if calibration is not None:
        if not isinstance(calibration, dict):
            raise CheckpointError(f"{path}: calibration must be a dict or None, got {type(calibration).__name__}")
        for key in ("a", "b"):
            _finite_number(calibration.get(key), path, f"calibration.{key}")
        if "tau_deg" in calibration and not 0 < _finite_number(calibration["tau_deg"], path,
                                                               "calibration.tau_deg") <= 180:
            raise CheckpointError(f"{path}: calibration.tau_deg must be in (0, 180], got {calibration['tau_deg']}")
    data = ckpt.get("data", {})
    metrics = ckpt.get("metrics", {})
    if not isinstance(data, dict) or not isinstance(metrics, dict):
        raise CheckpointError(f"{path}: data and metrics must be dicts")
    seed = ckpt.get("seed", 0)
    if isinstance(seed, bool) or not isinstance(seed, int):
        raise CheckpointError(f"{path}: seed must be an integer, got {seed!r}")
    head.eval()
    return GeoCondModel(head=head, mean=mean, std=std, feature_names=names, psi_names=psi_names,
                        backbone=ckpt_backbone, teacher=teacher, residual=bool(ckpt.get("residual", False)),
                        seed=int(seed), data=data, metrics=metrics, calibration=calibration,
                        gate_threshold=gate_threshold)
