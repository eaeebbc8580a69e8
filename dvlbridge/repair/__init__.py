"""Estimators of missing bottom-track beams and the fallback chain that runs them."""
