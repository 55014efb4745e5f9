"""Explanations and the numbers behind them: Grad-CAM per modality, CEC attention, PCA, scores.

``convitac explain`` (:func:`convitac.explain.report.explain`) draws the pictures and scores
them against the synthetic world's ground-truth contact (``meta["contact_px"]``,
``meta["contact_mask"]``); on data without it, pictures only.
"""
