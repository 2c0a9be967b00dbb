"""From sparse edits to a desired force scale: the GP on rho(t)."""
