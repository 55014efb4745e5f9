import pytest

import convitac
from convitac.registry import Registry


def test_register_create_and_list():
    reg = Registry("thing")

    @reg.register()
    def small(x=1):
        return ("small", x)

    reg.register("big")(lambda x=2: ("big", x))
    assert reg.names() == ["big", "small"]
    assert reg.names("s*") == ["small"]
    assert reg.create("small", x=5) == ("small", 5)
    assert "big" in reg and len(reg) == 2


def test_unknown_and_duplicate_names():
    reg = Registry("thing")
    reg.register("a")(lambda: 1)
    with pytest.raises(ValueError, match="unknown thing 'b'; available: a"):
        reg.create("b")
    with pytest.raises(ValueError, match="already registered"):
        reg.register("a")(lambda: 2)


def test_public_lists():
    assert "test_convitac" in convitac.list_models()
    assert {"synthetic", "folder"} <= set(convitac.list_datasets())
    assert {"dino_vit_s16", "vit_tiny", "resnet18", "test_vit"} <= set(convitac.list_encoders())
