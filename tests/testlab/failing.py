"""A strategy whose every job raises, named ``testlab.failing:make_failing`` in a config: what
the executors do with a job that fails (importable by Ray workers: the tests put this folder on
their PYTHONPATH)."""

MESSAGE = "this strategy always fails"


def make_failing(model, ctx):
    raise RuntimeError(MESSAGE)
