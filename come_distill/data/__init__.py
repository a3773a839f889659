"""Old home of the DataModules, kept as aliases for configs that name them; the code is in `come_distill.training`."""
