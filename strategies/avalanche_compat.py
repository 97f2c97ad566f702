"""Every use of Avalanche 0.6.0 internals, in one place, each with why it is needed.

An Avalanche upgrade that renames one of these breaks here, and
``tests/test_avalanche_baselines.py`` / ``tests/test_urma.py`` say so.
"""

from __future__ import annotations

import copy
from typing import TYPE_CHECKING

from torch import nn

if TYPE_CHECKING:
    from avalanche.training.plugins import LwFPlugin
    from avalanche.training.templates import SupervisedTemplate


def plain_criterion(strategy: SupervisedTemplate) -> nn.Module:
    """The loss module given to the template. A template that overrides ``criterion()`` (URMA's
    training loss) still evaluates with it; Avalanche keeps it only as ``_criterion``."""
    return strategy._criterion


def install_lwf_previous_model(plugin: LwFPlugin, model: nn.Module, num_classes: int) -> None:
    """Make ``model`` LwF's previous model, with every class a previously active unit.

    LwF distils only from a second experience on, and has no public way to set the teacher; in
    the independent protocol each job trains one experience from the pre-trained network."""
    lwf = plugin.lwf
    lwf.prev_model = copy.deepcopy(model).train()  # as Avalanche copies it after an experience
    lwf.prev_classes_by_task[0] = set(range(num_classes))
    lwf.expcount = max(lwf.expcount, 1)


def count_pretraining_as_experience(strategy: SupervisedTemplate) -> None:
    """EWC adds its penalty only when ``clock.train_exp_counter > 0``: pre-training counts as
    experience 0, whose importances were installed by hand."""
    if strategy.clock.train_exp_counter == 0:
        strategy.clock.train_exp_counter = 1
