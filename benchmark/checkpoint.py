"""Network checkpoints: weights plus what is needed to rebuild, check and resume them.

A checkpoint is a dict of tensors and plain containers only, so it loads with
``torch.load(weights_only=True)`` (no code runs on load)::

    format, model (registered name), num_classes, classes (NYU40 names), model_options,
    image_size (training h, w), state_dict, config (resolved config dict), metrics, epoch,
    optimizer (state dict, for resume), extra (e.g. RNG state, MLflow run id)

Writes are atomic (:func:`scenecl.benchmark.files.atomic_path`): a killed process never leaves a
torn file.
"""

from __future__ import annotations

import pickle
from pathlib import Path
from typing import Any

import torch
from torch import nn

from scenecl.benchmark.config import ModelConfig
from scenecl.benchmark.errors import UserError
from scenecl.benchmark.files import atomic_path
from scenecl.benchmark.models import build_model
from scenecl.mapping.nyu40 import NAMES, NUM_CLASSES

FORMAT = 1
REQUIRED = ("format", "model", "num_classes", "classes", "state_dict", "image_size")


def class_names(num_classes: int) -> list[str]:
    """Names of network classes 0..num_classes-1 (= NYU40 ids 1..num_classes)."""
    return list(NAMES[1 : num_classes + 1])


def save_checkpoint(
    path: str | Path,
    model: nn.Module,
    model_cfg: ModelConfig,
    image_size: tuple[int, int],
    *,
    config: dict | None = None,
    metrics: dict | None = None,
    epoch: int | None = None,
    optimizer: torch.optim.Optimizer | None = None,
    extra: dict | None = None,
) -> Path:
    path = Path(path)
    payload: dict[str, Any] = {
        "format": FORMAT,
        "model": model_cfg.name,
        "num_classes": model_cfg.num_classes,
        "classes": class_names(model_cfg.num_classes),
        "model_options": {"aux": model_cfg.aux, "options": dict(model_cfg.options)},
        "image_size": [int(s) for s in image_size],
        "state_dict": {k: v.detach().cpu() for k, v in model.state_dict().items()},
        "config": config,
        "metrics": metrics,
        "epoch": epoch,
        "optimizer": optimizer.state_dict() if optimizer is not None else None,
        "extra": extra or {},
    }
    with atomic_path(path) as tmp:
        torch.save(payload, tmp)
    return path


def load_checkpoint(path: str | Path, map_location: str | torch.device = "cpu") -> dict:
    """Read a checkpoint (weights only); :class:`UserError` if missing, corrupt or foreign."""
    path = Path(path)
    if not path.is_file():
        raise UserError(
            f"checkpoint {path} does not exist; check the path or run `scenecl pretrain`"
        )
    try:
        ckpt = torch.load(path, map_location=map_location, weights_only=True)
    except (pickle.UnpicklingError, RuntimeError, EOFError, OSError, ValueError) as e:
        first = str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__
        raise UserError(
            f"checkpoint {path} cannot be read as a scenecl checkpoint ({first}); "
            "it may be truncated or from another program: re-create it with `scenecl pretrain`"
        ) from None
    missing = [k for k in REQUIRED if not isinstance(ckpt, dict) or k not in ckpt]
    if missing:
        raise UserError(f"checkpoint {path} is not a scenecl checkpoint (no {', '.join(missing)})")
    if ckpt["format"] != FORMAT:
        raise UserError(
            f"checkpoint {path} has format {ckpt['format']}; this version reads format {FORMAT}"
        )
    if ckpt["num_classes"] != NUM_CLASSES:  # would fail in ModelConfig with a less clear message
        raise UserError(
            f"checkpoint {path} has num_classes {ckpt['num_classes']!r}; the label space is NYU40 "
            f"({NUM_CLASSES} classes)"
        )
    return ckpt


def model_config_of(ckpt: dict) -> ModelConfig:
    opts = ckpt.get("model_options") or {}
    return ModelConfig(
        name=ckpt["model"], num_classes=ckpt["num_classes"], aux=opts.get("aux", False),
        options=opts.get("options", {}),
    )


def check_compatible(ckpt: dict, path: str | Path, model_cfg: ModelConfig,
                     image_size: tuple[int, int] | None = None) -> None:
    """Refuse a checkpoint of another network, class set or training resolution."""
    wanted = {
        "model": model_cfg.name,
        "num_classes": model_cfg.num_classes,
        "classes": class_names(model_cfg.num_classes),
    }
    if image_size is not None:
        wanted["image_size"] = [int(s) for s in image_size]
    diffs = [f"{k}: checkpoint has {ckpt.get(k)!r}, config wants {v!r}"
             for k, v in wanted.items() if ckpt.get(k) != v]
    if diffs:
        raise UserError(f"checkpoint {path} does not fit this config:\n  " + "\n  ".join(diffs))


def load_weights(model: nn.Module, ckpt: dict, path: str | Path) -> nn.Module:
    """Load the checkpoint's weights into ``model``, refusing any key or shape mismatch."""
    own = model.state_dict()
    theirs = ckpt["state_dict"]
    missing = sorted(set(own) - set(theirs))
    unexpected = sorted(set(theirs) - set(own))
    shapes = [f"{k}: {tuple(theirs[k].shape)} vs model {tuple(own[k].shape)}"
              for k in own.keys() & theirs.keys() if theirs[k].shape != own[k].shape]
    if missing or unexpected or shapes:
        parts = []
        if missing:
            parts.append(f"missing {len(missing)} tensor(s), e.g. {missing[:3]}")
        if unexpected:
            parts.append(f"{len(unexpected)} unexpected tensor(s), e.g. {unexpected[:3]}")
        if shapes:
            parts.append(f"{len(shapes)} shape mismatch(es), e.g. {shapes[:3]}")
        raise UserError(
            f"checkpoint {path} (model {ckpt['model']!r}) does not match the network: "
            + "; ".join(parts)
        )
    model.load_state_dict(theirs)
    return model


def model_from_checkpoint(
    path: str | Path,
    device: str | torch.device = "cpu",
    model_cfg: ModelConfig | None = None,
    image_size: tuple[int, int] | None = None,
) -> tuple[nn.Module, dict]:
    """(network with the checkpoint's weights on ``device``, checkpoint dict). With
    ``model_cfg`` / ``image_size`` the checkpoint must match them."""
    ckpt = load_checkpoint(path)
    if model_cfg is not None:
        check_compatible(ckpt, path, model_cfg, image_size)
    model = build_model(model_config_of(ckpt))
    load_weights(model, ckpt, path)
    return model.to(device), ckpt
