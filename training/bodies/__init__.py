"""Generators of the body models shipped with NoiseTail (see ``anny_to_smpl``)."""
