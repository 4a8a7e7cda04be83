"""Training of neural SDFs (see train_sdf.py)."""
