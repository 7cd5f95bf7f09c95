"""Balanced regression (the paper's relevance weighting and tail oversampling, and Balanced MSE).

``relevance`` (rho per corpus frame from the VAE prior's reconstruction error), ``anchors`` (tail
anchors, latent oversampling), ``source`` (the "balanced" training sample source), ``bmse``
(Balanced MSE, the competing loss), ``tail_bench`` (the tail benchmark). CLI: ``python -m
training.balance {relevance,tail-bench}``; the ablation is ``python -m training.ablate``.
"""
