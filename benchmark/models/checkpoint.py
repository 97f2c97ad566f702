"""Network checkpoints: weights plus what is needed to rebuild, check and resume them.

A checkpoint is a dict of tensors and plain containers only, so it loads with
``torch.load(weights_only=True)`` (no code runs on load)::

    format, model (registered name), num_classes, classes (NYU40 names), model_options,
    image_size (training h, w), state_dict, config (resolved config dict), metrics, epoch,
    optimizer (state dict, for resume), extra (e.g. RNG state, MLflow run id)

Writes are atomic (:func:`scenecl.benchmark.files.atomic_path`): a killed process never leaves a
torn file.

Reading refuses, with a :class:`UserError` that names the file and says what to do:

- :class:`CorruptCheckpointError` (``.path``, ``.found``): the file cannot be read as a scenecl
  checkpoint (empty, truncated, text, another program's file). Files scenecl can make again
  are made again by their owner:
  :func:`scenecl.benchmark.pipeline.pretraining.ensure_pretrained` rebuilds a damaged cached
  network and drops a damaged ``last.pt``; ``scenecl run`` redoes a job whose checkpoint
  (``runs/<run>/checkpoints/<job>.pt``) is damaged.
- :class:`NonFiniteWeightsError`: the weights hold NaN or inf. Training again with the same
  settings makes the same weights, so nothing rebuilds it.
"""

from __future__ import annotations

import hashlib
import logging
import pickle
import zipfile
from pathlib import Path
from typing import Any

import torch
from torch import nn

from scenecl.benchmark.config import ModelConfig
from scenecl.benchmark.errors import UserError
from scenecl.benchmark.files import atomic_path
from scenecl.benchmark.models.registry import build_model
from scenecl.mapping.nyu40 import NAMES, NUM_CLASSES

log = logging.getLogger(__name__)

FORMAT = 1
REQUIRED = ("format", "model", "num_classes", "classes", "state_dict", "image_size")
WHAT_IT_IS = ("a checkpoint is the .pt file that `scenecl pretrain` or `scenecl run` writes, "
              "a PyTorch archive of a network's weights and config")


class CorruptCheckpointError(UserError):
    """A file that cannot be read as a scenecl checkpoint. ``path``: the file; ``found``: what
    it holds instead, in a few words ("an empty file", "a truncated PyTorch archive")."""

    def __init__(self, path: str | Path, found: str, message: str):
        super().__init__(message)
        self.path = Path(path)
        self.found = found


class NonFiniteWeightsError(UserError):
    """A checkpoint whose weights hold NaN or inf (``path``, ``tensors``: their names)."""

    def __init__(self, path: str | Path, tensors: list[str], message: str):
        super().__init__(message)
        self.path = Path(path)
        self.tensors = tensors


def origin(path: str | Path) -> str:
    """Who made the file at ``path``: ``run`` (a job of ``scenecl run``: runs/<run>/checkpoints/),
    ``pretrained`` (the cache's <cache_dir>/pretrain/<key>/model.pt), ``resume`` (pre-training's
    last.pt), or ``file`` (anything else: the user's)."""
    p = Path(path)
    if p.name == "last.pt":
        return "resume"
    run_dir = p.parent.parent
    if p.parent.name == "checkpoints" and ((run_dir / "jobs").is_dir()
                                           or (run_dir / "config.yaml").is_file()):
        return "run"
    if p.name == "model.pt" and p.parent.parent.name == "pretrain":
        return "pretrained"
    return "file"


def remedy(path: str | Path) -> str:
    """What to do about a damaged checkpoint at ``path``, by who made it."""
    p = Path(path)
    return {
        "run": f"it is the output of job {p.stem} of run {p.parent.parent.name}: rerun the same "
               "`scenecl run` command, which redoes that job",
        "pretrained": "it is the cached pre-trained network: `scenecl pretrain` or `scenecl run` "
                      "with the same config trains it again",
        "resume": "it is pre-training's resume file: delete it, pre-training then restarts "
                  "from its first epoch",
    }.get(origin(p), f"replace it with a checkpoint; {WHAT_IT_IS}")


def _found(path: Path) -> tuple[str, bool]:
    """(what the file holds, in a few words; whether it may be a PyTorch file at all)."""
    size = path.stat().st_size
    if size == 0:
        return "an empty file (0 bytes)", False
    with open(path, "rb") as f:
        head = f.read(512)
    if head.startswith(b"PK\x03\x04"):
        try:
            with zipfile.ZipFile(path) as z:
                names = z.namelist()
        except (zipfile.BadZipFile, OSError, EOFError):
            return f"a truncated or damaged PyTorch archive ({size} bytes)", True
        if not any(n.endswith("data.pkl") for n in names):
            return f"a zip archive without PyTorch data (members {names[:3]})", False
        return f"a damaged PyTorch archive ({size} bytes)", True
    if head.startswith(b"\x80"):  # a pickle: PyTorch's legacy format
        return f"a damaged pickle ({size} bytes)", True
    for magic, kind in ((b"\x89PNG", "a PNG image"), (b"\xff\xd8\xff", "a JPEG image"),
                        (b"\x93NUMPY", "a NumPy array (.npy)"), (b"SQLite format", "an SQLite "
                        "database")):
        if head.startswith(magic):
            return kind, False
    try:
        text = head.decode("utf-8")
    except UnicodeDecodeError:
        return f"binary data ({size} bytes) that is not a PyTorch file", False
    first = text.strip().splitlines()[0][:60] if text.strip() else ""
    return f"a text file ({size} bytes) starting {first!r}", False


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


def _not_a_checkpoint(path: Path, found: str) -> CorruptCheckpointError:
    fix = remedy(path) if origin(path) != "file" else "pass the path of one instead"
    return CorruptCheckpointError(
        path, found, f"{path} is not a checkpoint but {found}; {WHAT_IT_IS}: {fix}")


def load_checkpoint(path: str | Path, map_location: str | torch.device = "cpu") -> dict:
    """Read a checkpoint (weights only). :class:`UserError` if it is missing or of another
    format, :class:`CorruptCheckpointError` if it is not a readable scenecl checkpoint,
    :class:`NonFiniteWeightsError` if its weights hold NaN or inf."""
    path = Path(path)
    if not path.is_file():
        what = "is a folder, not a file" if path.is_dir() else "does not exist"
        fix = remedy(path) if origin(path) in ("run", "pretrained") else \
            "check the path, or run `scenecl pretrain`"
        raise UserError(f"checkpoint {path} {what}; {fix}")
    with open(path, "rb") as f:
        head = f.read(4)
    if not head.startswith((b"PK\x03\x04", b"\x80")):  # neither PyTorch's zip nor a pickle
        raise _not_a_checkpoint(path, _found(path)[0])
    try:
        ckpt = torch.load(path, map_location=map_location, weights_only=True)
    except Exception as e:  # a damaged archive or pickle fails in many ways
        found, torch_file = _found(path)
        intact = found.startswith("a damaged PyTorch archive")  # its zip directory reads fine
        if intact and isinstance(e, pickle.UnpicklingError):  # e.g. a whole pickled model
            found, torch_file = "a PyTorch file of another program (it pickles code)", False
        if not torch_file:
            raise _not_a_checkpoint(path, found) from None
        log.debug("torch.load(%s): %r", path, e)
        raise CorruptCheckpointError(
            path, found, f"checkpoint {path} cannot be read: it is {found}, probably cut short "
            f"by a full disk, a killed copy or a download that did not finish; {remedy(path)}"
        ) from None
    missing = [k for k in REQUIRED if not isinstance(ckpt, dict) or k not in ckpt]
    if missing:
        found = "a PyTorch file of another program"
        raise CorruptCheckpointError(
            path, found, f"checkpoint {path} is not a scenecl checkpoint (no "
            f"{', '.join(missing)}): it is {found}; {remedy(path)}")
    if not isinstance(ckpt["state_dict"], dict):
        raise CorruptCheckpointError(path, "a checkpoint without weights",
                                     f"checkpoint {path} has no weights (state_dict is "
                                     f"{type(ckpt['state_dict']).__name__}); {remedy(path)}")
    if ckpt["format"] != FORMAT:
        raise UserError(
            f"checkpoint {path} has format {ckpt['format']}; this version reads format {FORMAT}"
        )
    if ckpt["num_classes"] != NUM_CLASSES:  # would fail in ModelConfig with a less clear message
        raise UserError(
            f"checkpoint {path} has num_classes {ckpt['num_classes']!r}; the label space is NYU40 "
            f"({NUM_CLASSES} classes)"
        )
    bad = [k for k, v in ckpt["state_dict"].items()
           if torch.is_tensor(v) and v.is_floating_point() and not bool(torch.isfinite(v).all())]
    if bad:
        raise NonFiniteWeightsError(
            path, bad, f"checkpoint {path} has NaN or infinite weights in {len(bad)} tensor(s), "
            f"e.g. {bad[:3]}: the training that wrote it diverged, and training again with the "
            "same settings diverges again. Lower its learning rate (pretrain.lr, adapt.lr_max), "
            "then train again (--force)")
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
        raise UserError(f"checkpoint {path} does not fit this config: " + "; ".join(diffs))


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


def weights_hash(model: torch.nn.Module) -> str:
    h = hashlib.sha256()
    for k, v in model.state_dict().items():
        h.update(k.encode())
        h.update(v.detach().cpu().contiguous().numpy().tobytes())
    return h.hexdigest()[:16]
