"""Pose priors: the simple Gaussian-mixture prior (``gmm``) until a VAE prior is trained."""
