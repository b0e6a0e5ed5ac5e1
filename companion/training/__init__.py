"""Training of the neural DT models (torch lives here and only here)."""
