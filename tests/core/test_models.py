"""bliss_core.models: the model cache (keyed by content, bounded, resettable, picklable) and model versions."""

import pickle

from bliss_core.models import ModelCache, model_version


def test_the_cache_loads_once_per_key_keeps_the_most_recent_and_clears():
    cache, loads = ModelCache(size=2), []

    def load(name):
        return lambda: loads.append(name) or name

    assert cache.get(("a",), load("a")) == "a" and cache.get(("a",), load("a")) == "a"
    cache.get(("b",), load("b"))
    cache.get(("a",), load("a"))  # a is now the most recent
    cache.get(("c",), load("c"))  # evicts b
    cache.get(("b",), load("b"))
    assert loads == ["a", "b", "c", "b"]
    cache.clear()
    cache.get(("a",), load("a"))
    assert loads[-1] == "a" and len(loads) == 5


def test_a_pickled_cache_arrives_empty():
    cache = ModelCache(size=4)
    cache.get(("a",), lambda: object())
    copy = pickle.loads(pickle.dumps(cache))
    assert copy.size == 4 and copy.get(("a",), lambda: "fresh") == "fresh"


def test_model_version_names_the_shape_space_the_trained_weights_and_the_settings():
    assert model_version("p" * 16, None, "c" * 16) == "pca-pppppppppppp.njf-none.cfg-cccccccccccc"
    assert model_version("p" * 16, "w" * 16, "c" * 16) == "pca-pppppppppppp.njf-wwwwwwwwwwww.cfg-cccccccccccc"
