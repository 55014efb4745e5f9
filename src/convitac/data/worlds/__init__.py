"""Synthetic visual-tactile worlds: generated samples with known ground truth and known limits.

``procedural`` draws scenes and GelSight-style touches in numpy/torch at thousands of samples per
second; each world records the contact in ``meta`` and can compute the best accuracy one modality
alone allows (``limits``).
"""
