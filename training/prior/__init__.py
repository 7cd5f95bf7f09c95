"""Pose priors: the Gaussian-mixture prior (``gmm``) and the paper's VAE prior RVPoser (``rvposer``,
with its sample metrics in ``metrics``); both export files that ``core.fit.prior.load_pose_prior`` reads."""
