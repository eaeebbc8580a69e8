"""Training of the repair networks (PyTorch; imported only by ``dvlbridge train``)."""
