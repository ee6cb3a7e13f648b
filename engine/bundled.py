"""The model bundled with the package.

Until a trained model ships, the bundled model is a random initialisation made with numpy from a
fixed seed on first use (so no multi-megabyte blob lives in git) and flagged untrained in its
descriptor, which makes loading it warn.
"""

from __future__ import annotations

import functools

from .weights import Descriptor, encode_weights, random_state

BUNDLED_SEED = 20180101


@functools.lru_cache(maxsize=1)
def bundled_weights() -> bytes:
    """The weights.bin image of the bundled model."""
    descriptor = Descriptor(untrained=True)
    return encode_weights(random_state(descriptor, seed=BUNDLED_SEED), descriptor)
