"""Training NR2-Net on generated scenes with exact ground truth."""
