"""Built-in synthetic scenes with exact ground truth."""
