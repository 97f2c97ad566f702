"""Label encodings. Files and metrics use NYU40 ids (0 = unlabeled / undefined); the network uses
class index = id - 1 with ``IGNORE_INDEX`` for 0, so losses skip unlabeled pixels."""

import numpy as np
import torch

IGNORE_INDEX = -1


def to_target(labels: np.ndarray | torch.Tensor) -> torch.Tensor:
    """NYU40 ids (uint8) → long class indices, 0 → IGNORE_INDEX."""
    t = torch.as_tensor(np.asarray(labels) if not torch.is_tensor(labels) else labels)
    return t.long() - 1


def to_nyu40(target: torch.Tensor) -> torch.Tensor:
    """Class indices (or argmax predictions) → NYU40 ids as uint8; IGNORE_INDEX → 0."""
    return (target + 1).clamp(min=0).to(torch.uint8)
