"""``retnav-console``'s configuration schema (``configs/console.yaml``) and its refusal."""

from __future__ import annotations

import ipaddress
from dataclasses import dataclass

from retnav.errors import ConfigError, RetnavError
from retnav.nav.config import NavigateApp
from retnav.validate import boolean, integer, number, positive

#: The eye kinds the console can switch to, and the protocol (controller settings) each
#: starts with when switched from the page.
EYE_PROTOCOLS = {"intact": "console_intact", "open_sky": "open_sky_cc"}


class ConsoleRefused(RetnavError):
    """A console request that is refused (nothing moved): ``status`` is the HTTP status
    (400 bad input, 409 not now), the message says why and what would be accepted."""

    def __init__(self, message: str, status: int = 400) -> None:
        super().__init__(message)
        self.status = status


@dataclass
class ConsoleApp(NavigateApp):
    """``retnav-console``: the navigation runner behind a local web page.

    Besides :class:`NavigateApp`'s groups (``eye=``, ``eye.seed=``, ``predictor=``,
    ``protocol=`` for the controller settings, ``drift=``):

    Attributes:
        host: the address to bind; 127.0.0.1 (loopback) unless told otherwise.
        port: the TCP port; 0 picks a free one (the URL printed says which).
        foxglove: also serve the live streams through foxglove-sdk's WebSocket server.
        foxglove_port: that server's port.
        realtime: step the world at the camera rate (False: as fast as it computes).
        reach_radius_mm: a click whose retinal point (on the anatomical prior sphere) lies
            farther than this from the point under the view's centre is out of reach (mm).
        retract_mm: how far "retract" draws the tip back along the shaft (mm).
        retract_speed_mm_s: at what speed (mm/s).
        drift_demo_mm: the size of the head movement the page's drift button starts (mm).
        jpeg_quality: the viewer's frames, JPEG quality 1-100.
    """

    host: str = "127.0.0.1"
    port: int = 8765
    foxglove: bool = False
    foxglove_port: int = 8766
    realtime: bool = True
    reach_radius_mm: float = 3.0
    retract_mm: float = 1.0
    retract_speed_mm_s: float = 1.0
    drift_demo_mm: float = 0.3
    jpeg_quality: int = 80
    output_dir: str = "data/console"

    def validate(self) -> ConsoleApp:
        super().validate()
        try:
            ok = self.host == "localhost" or ipaddress.ip_address(self.host).version == 4
        except ValueError:
            ok = False
        if not ok:
            raise ConfigError("host", self.host, "an IPv4 address such as 127.0.0.1 "
                              "(loopback, the default) or 0.0.0.0 (every interface)")
        integer("port", self.port, 0, 65535)
        integer("foxglove_port", self.foxglove_port, 1, 65535)
        for name in ("foxglove", "realtime"):
            boolean(name, getattr(self, name))
        positive("reach_radius_mm", self.reach_radius_mm, " mm")
        number("retract_mm", self.retract_mm, 0.0, 5.0, lo_open=True, unit=" mm")
        number("retract_speed_mm_s", self.retract_speed_mm_s, 0.0, self.robot.v_max_mm_s,
               lo_open=True, unit=f" mm/s (at most robot.v_max_mm_s = {self.robot.v_max_mm_s})")
        number("drift_demo_mm", self.drift_demo_mm, 0.0, 3.0, lo_open=True, unit=" mm")
        integer("jpeg_quality", self.jpeg_quality, 1, 100)
        if self.eye.kind not in EYE_PROTOCOLS:
            raise ConfigError("eye.kind", self.eye.kind, " | ".join(EYE_PROTOCOLS))
        return self

    @property
    def loopback(self) -> bool:
        """True when the server is reachable only from this machine."""
        return self.host == "localhost" or ipaddress.ip_address(self.host).is_loopback


def register() -> None:
    """Store every schema and the console's in Hydra's ConfigStore (idempotent)."""
    from retnav.configs import register as register_all

    register_all().store(name="console_schema", node=ConsoleApp)


def load_console(overrides: list[str] | None = None) -> ConsoleApp:
    """Compose ``configs/console.yaml`` with ``overrides`` and validate it."""
    from retnav.configs import load

    register()
    app = load("console", overrides)
    if not isinstance(app, ConsoleApp):  # pragma: no cover - the defaults list says so
        raise ConfigError("console.yaml", type(app).__name__, "the console_schema")
    return app.validate()
