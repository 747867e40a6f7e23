"""Screen-space geometry without weights: projection and lookup, references, the hybrid fallback, pixel strata."""
