"""The tests' own strategies, named by module path (``testlab.failing:make_failing``)."""
