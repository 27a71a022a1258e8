"""Training of the GeoCond head with the paper's losses (Sec. 3.4-3.5).

``L = L_u + L_g + lambda_r L_r`` per pair, averaged over a mini-batch:

* ``L_u``: for continuous teachers, ``(u - y_u)^2`` with ``y_u = log(1 + target)`` where target
  is the orbit variance (``orbit``, degrees), the feed-forward pose error (``gt``, degrees) or the
  cycle residual (``cycle``, degrees; pairs without a triangle carry no ``L_u``). For binary
  failure labels (``gt-fail``, ``1[e > tau]``) a binary cross-entropy with ``u`` as the logit.
* ``L_g = BCE(g, 1[e_BA < e_FF])``.
* ``L_r = (1 - |q~ . q*|) + (1 - t~ . t*)`` with ``(q*, t*)`` the better of the feed-forward
  and bundle-adjusted relative poses; ``lambda_r = 2`` with ``residual=True``, else 0.

``objective="nll"`` trains the heteroscedastic Gaussian-NLL baseline instead (Kendall & Gal 2017):
the feed-forward pose is the regression's mean, so its error ``e`` (the teacher's target, in
radians) is modelled as zero-mean Gaussian with a predicted log-variance ``s`` (the gate output),
``L = 0.5 (exp(-s) e^2 + s)``; no gate or residual loss. ``sigma = exp(s / 2)`` is its uncertainty.

Early stopping on the validation split's total loss (patience in epochs); Adam with weight decay;
deterministic for a seed on the CPU (``torch.manual_seed`` and a seeded batch order).

:func:`select_teacher` answers the paper's practical question, which supervision to use for a
backbone and training set: it trains one head per teacher and keeps the one whose uncertainty
ranks the *validation* pairs' pose error best (lowest AUSE); test pairs play no part.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from typing import Callable, Sequence

import numpy as np
import torch
import torch.nn.functional as F

from geocond_core.learn.config import FEATURE_NAMES, PSI_NAMES, TEACHERS, TrainConfig
from geocond_core.learn.head import GeoCondHead, GeoCondModel
from geocond_core.metrics import ause
from geocond_core.pairtable import COLUMNS, PairTable, TableError

__all__ = ["TEACHERS", "TrainConfig", "TrainResult", "concat_tables", "select_teacher", "teacher_target", "train_head"]

LAMBDA_R = 2.0
#: standardisation std of a dropped input (``TrainConfig.drop_features``); any |x| < 1e254 maps to 0.
DROPPED_STD = 1e300


@dataclass
class TrainResult:
    model: GeoCondModel
    history: list[dict[str, float]] = field(default_factory=list)
    best_epoch: int = 0


def teacher_target(table: PairTable, teacher: str, tau_deg: float = 30.0) -> tuple[np.ndarray, np.ndarray]:
    """``(y_u (P,), has_target (P,) bool)`` for ``teacher``; see the module docstring."""
    if teacher == "orbit":
        raw = table["orbit"]
    elif teacher == "gt":
        raw = table["err_ff"]
    elif teacher == "cycle":
        raw = table["cycle"]
    elif teacher == "gt-fail":
        e = table["err_ff"]
        return (e > tau_deg).astype(np.float64), np.isfinite(e)
    else:
        raise ValueError(f"teacher must be one of {TEACHERS}, got {teacher!r}")
    ok = np.isfinite(raw)
    return np.where(ok, np.log1p(np.where(ok, np.maximum(raw, 0.0), 0.0)), 0.0), ok


def concat_tables(tables: Sequence[PairTable]) -> PairTable:
    """One table of the rows of ``tables`` (in order), every row keeping its scene's split.

    For training on several sources at once (e.g. real-photo tables and a rendered one). Splits stay
    disjoint by scene: a scene name found in more than one table (the same scene folder in a tuple
    table and a pair table) must have the same split in each, else :class:`TableError`. A
    column outside :data:`pairtable.COLUMNS` is kept only when every table has it. ``meta``: the first
    table's ``backbone`` (all must agree), ``name`` the names joined by ``+``, ``families`` their union
    and ``sources`` the names in order.
    """
    if not tables:
        raise ValueError("concat_tables: no tables")
    split_of: dict[str, tuple[str, str]] = {}
    for t in tables:
        name = str(t.meta.get("name", "?"))
        for scene, split in sorted(set(zip(t["scene"].tolist(), t["split"].tolist()))):
            seen = split_of.setdefault(scene, (split, name))
            if seen[0] != split:
                raise TableError(f"scene {scene!r} is in split {seen[0]} of table {seen[1]!r} and in split {split} of "
                                 f"table {name!r}: splits must be disjoint by scene")
    backbones = {str(t.meta.get("backbone", "unknown")) for t in tables}
    if len(backbones) > 1:
        raise TableError(f"tables come from different backbones {sorted(backbones)}: train one head per backbone")
    keys = [k for k in tables[0].columns if k in COLUMNS or all(k in t.columns for t in tables)]
    columns = {k: np.concatenate([np.asarray(t[k]) for t in tables]) for k in keys}
    names = [str(t.meta.get("name", "")) for t in tables]
    families = sorted({str(f) for t in tables for f in t.meta.get("families", [])})
    return PairTable(columns, {"backbone": backbones.pop(), "name": "+".join(names), "families": families,
                               "sources": names})


def _residual_target(table: PairTable) -> np.ndarray:
    better_ba = table["err_ba"] < table["err_ff"]
    return np.where(better_ba[:, None], table["psi_ba"], table["psi"])


def _standardisation(x: np.ndarray, drop: Sequence[str]) -> tuple[np.ndarray, np.ndarray]:
    names = FEATURE_NAMES + PSI_NAMES
    unknown = sorted(set(drop) - set(names))
    if unknown:
        raise ValueError(f"drop_features: unknown feature names {unknown}")
    mean, std = x.mean(axis=0), x.std(axis=0)
    std = np.where(std > 1e-9, std, 1.0)
    # x / 1e300 underflows to exactly 0 in the head's float32 input: the input carries nothing (a finite
    # std, so the checkpoint passes load_checkpoint's finiteness check; inf was used before, which does not)
    for name in drop:
        mean[names.index(name)], std[names.index(name)] = 0.0, DROPPED_STD
    return mean, std


def _losses(head: GeoCondHead, x: torch.Tensor, yu: torch.Tensor, has_u: torch.Tensor, yg: torch.Tensor,
            yr: torch.Tensor, binary: bool, lambda_r: float, nll: bool = False) -> tuple[torch.Tensor, dict[str, float]]:
    u, g_logit, r = head(x)
    if nll:  # yu holds the raw target in radians here
        s = g_logit.clamp(-12.0, 12.0)
        per = 0.5 * (torch.exp(-s) * yu**2 + s)
        loss = (per * has_u).sum() / has_u.sum().clamp(min=1.0)
        return loss, {"L_nll": float(loss.detach()), "L": float(loss.detach())}
    if binary:
        lu_all = F.binary_cross_entropy_with_logits(u, yu, reduction="none")
    else:
        lu_all = (u - yu) ** 2
    lu = (lu_all * has_u).sum() / has_u.sum().clamp(min=1.0)
    lg = F.binary_cross_entropy_with_logits(g_logit, yg)
    total = lu + lg
    parts = {"L_u": float(lu.detach()), "L_g": float(lg.detach())}
    if lambda_r > 0:
        q = F.normalize(r[:, :4], dim=1)
        t = F.normalize(r[:, 4:], dim=1)
        lr = ((1 - (q * yr[:, :4]).sum(1).abs()) + (1 - (t * yr[:, 4:]).sum(1))).mean()
        total = total + lambda_r * lr
        parts["L_r"] = float(lr.detach())
    parts["L"] = float(total.detach())
    return total, parts


def train_head(table: PairTable, config: TrainConfig = TrainConfig(), *,
               progress: Callable[[int, dict[str, float]], None] | None = None) -> TrainResult:
    """Train on ``table.split("train")`` with early stopping on ``table.split("val")``.

    Returns the model at the best validation epoch. ``progress(epoch, metrics)`` is called after
    every epoch (e.g. to drive a progress bar).
    """
    if config.teacher not in TEACHERS:
        raise ValueError(f"teacher must be one of {TEACHERS}, got {config.teacher!r}")
    train, val = table.split("train"), table.split("val")
    if len(train) == 0 or len(val) == 0:
        raise ValueError(f"need train and val rows (got {len(train)} train, {len(val)} val)")
    torch.manual_seed(config.seed)
    rng = np.random.default_rng(config.seed)
    if config.objective not in ("geocond", "nll"):
        raise ValueError(f"objective must be 'geocond' or 'nll', got {config.objective!r}")
    nll = config.objective == "nll"
    binary = config.teacher == "gt-fail" and not nll
    lambda_r = LAMBDA_R if config.residual else 0.0

    def tensors(t: PairTable):
        x = np.concatenate([t["phi"], t["psi"]], axis=1)
        yu, has_u = teacher_target(t, config.teacher, config.tau_deg)
        if nll:
            yu = np.radians(np.expm1(yu))
        yg = (t["err_ba"] < t["err_ff"]).astype(np.float64)
        return x, yu, has_u, yg, _residual_target(t)

    x_tr, *y_tr = tensors(train)
    x_va, *y_va = tensors(val)
    if not y_tr[1].any():
        raise ValueError(f"teacher {config.teacher!r}: no training row has a target")
    mean, std = _standardisation(x_tr, config.drop_features)

    def as_t(x, yu, has_u, yg, yr):
        return (torch.from_numpy(((x - mean) / std).astype(np.float32)), torch.from_numpy(yu.astype(np.float32)),
                torch.from_numpy(has_u.astype(np.float32)), torch.from_numpy(yg.astype(np.float32)),
                torch.from_numpy(yr.astype(np.float32)))

    tr, va = as_t(x_tr, *y_tr), as_t(x_va, *y_va)
    head = GeoCondHead(hidden=config.hidden, dropout=config.dropout)
    opt = torch.optim.Adam(head.parameters(), lr=config.lr, weight_decay=config.weight_decay)
    best = (np.inf, 0, {k: v.clone() for k, v in head.state_dict().items()})
    history: list[dict[str, float]] = []
    n = len(train)
    for epoch in range(config.max_epochs):
        head.train()
        order = torch.from_numpy(rng.permutation(n))
        for start in range(0, n, config.batch_size):
            idx = order[start:start + config.batch_size]
            loss, _ = _losses(head, *(a[idx] for a in tr), binary=binary, lambda_r=lambda_r, nll=nll)
            opt.zero_grad()
            loss.backward()
            opt.step()
        head.eval()
        with torch.no_grad():
            _, val_parts = _losses(head, *va, binary=binary, lambda_r=lambda_r, nll=nll)
        record = {"epoch": epoch, **{f"val_{k}": v for k, v in val_parts.items()}}
        history.append(record)
        if progress is not None:
            progress(epoch, record)
        if val_parts["L"] < best[0] - 1e-6:
            best = (val_parts["L"], epoch, {k: v.clone() for k, v in head.state_dict().items()})
        elif epoch - best[1] >= config.patience:
            break
    head.load_state_dict(best[2])
    head.eval()
    model = GeoCondModel(
        head=head, mean=mean, std=std, backbone=str(table.meta.get("backbone", "unknown")),
        teacher=config.teacher if not nll else f"nll-{config.teacher}", residual=config.residual, seed=config.seed,
        data={"table": str(table.meta.get("name", "")), "families": list(table.meta.get("families", [])),
              "n_train": int(n), "n_val": int(len(val)), "n_train_scenes": len(train.scenes),
              "n_val_scenes": len(val.scenes), "drop_features": list(config.drop_features)},
        metrics={"best_epoch": best[1], "best_val_loss": float(best[0]),
                 "first_val_loss": float(history[0]["val_L"])},
    )
    return TrainResult(model=model, history=history, best_epoch=best[1])


def select_teacher(table: PairTable, config: TrainConfig = TrainConfig(), teachers: Sequence[str] = TEACHERS, *,
                   progress: Callable[[str, int, dict[str, float]], None] | None = None
                   ) -> tuple[TrainResult, dict[str, float]]:
    """Train one head per teacher (``config`` otherwise) and keep the best on the validation split.

    A teacher without any target on the training rows (e.g. ``cycle`` on a table without
    triangles) is skipped. "Best" is the lowest AUSE of ``u`` against the validation pairs'
    feed-forward error ``err_ff``; ties go to the earlier teacher. Returns the chosen head's
    :class:`TrainResult` and ``{teacher: validation AUSE}`` for every teacher trained.
    ``progress(teacher, epoch, metrics)`` is forwarded from :func:`train_head`.
    """
    unknown = [t for t in teachers if t not in TEACHERS]
    if unknown or not teachers:
        raise ValueError(f"teachers: expected a non-empty subset of {TEACHERS}, got {list(teachers)}")
    train, val = table.split("train"), table.split("val")
    scores: dict[str, float] = {}
    best: tuple[float, TrainResult] | None = None
    for teacher in teachers:
        if not teacher_target(train, teacher, config.tau_deg)[1].any():
            continue
        cb = (lambda epoch, rec, t=teacher: progress(t, epoch, rec)) if progress is not None else None
        result = train_head(table, replace(config, teacher=teacher), progress=cb)
        score = float(ause(val["err_ff"], result.model.predict(val["phi"], val["psi"]).uncertainty))
        scores[teacher] = score
        if best is None or score < best[0]:
            best = (score, result)
    if best is None:
        raise ValueError(f"no teacher of {list(teachers)} has a target on the training rows")
    return best[1], scores
