"""Naive fine-tuning on the pseudo-labels (the paper's 2-FT): the shared recipe, no memory."""

from avalanche.training.templates import SupervisedTemplate

from strategies.base import StrategyContext, criterion, recipe_plugins, sgd


def make_finetune(model, ctx: StrategyContext, plugins: list | None = None) -> SupervisedTemplate:
    """SGD + 1cycle + augmentation on the experience's targets. ``plugins`` are added (replay)."""
    a = ctx.adapt
    return SupervisedTemplate(
        model=model,
        optimizer=sgd(model.parameters(), a),
        criterion=criterion(),
        train_mb_size=a.batch_size,
        train_epochs=a.epochs,
        eval_mb_size=2 * a.batch_size,
        device=ctx.device,
        plugins=[*(plugins or []), *recipe_plugins(ctx)],
        evaluator=ctx.evaluator,
    )
