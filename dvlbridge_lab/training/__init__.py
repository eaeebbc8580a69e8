"""Training data, the networks and their training (``torch`` comes with the train extra)."""
