"""weathergen: physics-based rain, lens-drop and haze synthesis for driving datasets.

Public effects (pure functions, physical units, explicit random generator):

- :func:`haze` - atmospheric scattering I = J t + A (1 - t), t = exp(-beta l)
- :func:`rain_streaks` - Marshall-Palmer drops, Atlas fall speed, projected streaks
- :func:`lens_drops` - spherical-cap drops on glass, refracted with Snell's law
"""

__version__ = "0.1.0"

from weathergen.camera import Camera  # noqa: E402
from weathergen.effects.drops import lens_drops  # noqa: E402
from weathergen.effects.haze import haze  # noqa: E402
from weathergen.effects.rain import rain_streaks  # noqa: E402
from weathergen.shards import open_shards  # noqa: E402

__all__ = ["Camera", "haze", "lens_drops", "open_shards", "rain_streaks", "__version__"]
