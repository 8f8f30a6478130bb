"""Controller designs for the seed plants (one module per plant)."""
