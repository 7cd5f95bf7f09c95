"""Fitting the body model to landmarks: Jacobians, per-frame solvers, the noise-aware fit."""
