"""The metrics of ``evaluate``: from the confusion matrix, equal to torchmetrics' definitions."""

import pytest
import torch

from convitac.engine.evaluate import accuracy_and_macro_f1, confusion_matrix, evaluate


def test_metrics_by_hand():
    # truth 0 0 1 1 2, predicted 0 1 1 1 0; class 3 never appears and is left out of the mean
    pred, target = torch.tensor([0, 1, 1, 1, 0]), torch.tensor([0, 0, 1, 1, 2])
    cm = confusion_matrix(pred, target, 4)
    assert cm.tolist() == [[1, 1, 0, 0], [0, 2, 0, 0], [1, 0, 0, 0], [0, 0, 0, 0]]
    acc, f1 = accuracy_and_macro_f1(cm)
    assert acc == pytest.approx(3 / 5)
    # F1: class 0: 2*1/(2+1+1) = 0.5; class 1: 2*2/(4+1+0) = 0.8; class 2: 0
    assert f1 == pytest.approx((0.5 + 0.8 + 0.0) / 3)
    assert accuracy_and_macro_f1(torch.zeros(3, 3, dtype=torch.long)) == (0.0, 0.0)
    with pytest.raises(ValueError, match=r"labels must lie in \[0, 4\)"):
        confusion_matrix(pred, torch.tensor([0, 0, 1, 1, 4]), 4)


def test_metrics_equal_torchmetrics():
    tm = pytest.importorskip("torchmetrics.classification")
    g = torch.Generator().manual_seed(0)
    for k, n in ((2, 7), (5, 40), (9, 13)):  # (9, 13): classes missing from truth and predictions
        target = torch.randint(k, (n,), generator=g)
        pred = torch.where(
            torch.rand(n, generator=g) < 0.5, target, torch.randint(k, (n,), generator=g)
        )
        cm = confusion_matrix(pred, target, k)
        acc, f1 = accuracy_and_macro_f1(cm)
        assert acc == pytest.approx(float(tm.MulticlassAccuracy(k, average="micro")(pred, target)))
        assert f1 == pytest.approx(float(tm.MulticlassF1Score(k, average="macro")(pred, target)))
        assert cm.tolist() == tm.MulticlassConfusionMatrix(k)(pred, target).tolist()


def test_evaluate_sums_the_batches(tiny_data):
    class Fixed(torch.nn.Module):  # predicts class (first vision pixel > 0.5)
        def forward(self, v, t):
            return torch.stack([v[:, 0, 0, 0, 0] <= 0.5, v[:, 0, 0, 0, 0] > 0.5], 1).float()

    out = evaluate(Fixed(), tiny_data, "grasp", 2, batch_size=7)
    whole = evaluate(Fixed(), tiny_data, "grasp", 2, batch_size=len(tiny_data))
    assert out["confusion"] == whole["confusion"] and sum(map(sum, out["confusion"])) == out["n"]
    assert out["accuracy"] == whole["accuracy"] and out["macro_f1"] == whole["macro_f1"]
