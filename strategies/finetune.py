"""Naive fine-tuning on the pseudo-labels (the paper's 2-FT): the shared recipe, no memory."""

from torch import nn

from scenecl.strategies.base import RecipeTemplate, StrategyContext, recipe_kwargs, recipe_plugins


def make_finetune(model: nn.Module, ctx: StrategyContext,
                  plugins: list | None = None) -> RecipeTemplate:
    """SGD + 1cycle + augmentation on the experience's targets. ``plugins`` are added (replay)."""
    return RecipeTemplate(
        **recipe_kwargs(model, ctx), plugins=[*(plugins or []), *recipe_plugins(ctx)]
    )
