"""[panel] of the cell configuration: where the operator's page listens and who may command through it.

On 127.0.0.1 (the default, the panel's own browser beside the belt) commands need no login: whoever is at
the screen is the operator. On any other address viewing stays open and every command needs a login
against `password_hash` (python -m app panel hash-password), so such an address without one is refused.
"""

from __future__ import annotations

import ipaddress
from dataclasses import dataclass, field

from app.config import CellConfig, ConfigError, toml

DEFAULT_PORT = 8080


@dataclass(frozen=True)
class PanelSettings:
    enabled: bool = field(default=True, metadata=toml())
    listen: str = field(default="127.0.0.1", metadata=toml())
    # 0 (serve --panel-port 0 only): any free port; the log says which
    port: int = field(default=DEFAULT_PORT, metadata=toml())
    # "scrypt$n$r$p$salt$hash" (app.panel.auth.hash_password); "" : none
    password_hash: str = field(default="", metadata=toml())
    camera_fps: float = field(default=3.0, metadata=toml())  # frames a second the live view sends to each viewer
    session_s: float = 8 * 3600.0  # a login lasts a shift

    @property
    def loopback(self) -> bool:
        return ipaddress.ip_address(self.listen).is_loopback

    @property
    def login_required(self) -> bool:
        """Commands need a login: the panel listens beyond this machine."""
        return not self.loopback


def from_config(cfg: CellConfig) -> PanelSettings:
    from app.panel.auth import parse_hash

    if "panel" not in cfg.tables:
        return PanelSettings()
    r = cfg.section("panel")
    d = PanelSettings()
    enabled = r.boolean("enabled") if r.has("enabled") else d.enabled
    listen = r.string("listen") if r.has("listen") else d.listen
    try:
        ipaddress.ip_address(listen)
    except ValueError:
        raise ConfigError(cfg.path, "panel.listen", "an IP address (127.0.0.1: the panel's own screen only)",
                          listen) from None
    port = r.integer("port", minimum=1) if r.has("port") else d.port
    if port > 65535:
        raise ConfigError(cfg.path, "panel.port", "a port, 1 to 65535", port)
    pw = r.string("password_hash") if r.has("password_hash") else ""
    if pw:
        try:
            parse_hash(pw)
        except ValueError as e:
            raise ConfigError(cfg.path, "panel.password_hash", f"a hash from `python -m app panel hash-password` "
                              f"({e})") from None
    fps = r.number("camera_fps", positive=True) if r.has("camera_fps") else d.camera_fps
    if fps > 15:
        raise ConfigError(cfg.path, "panel.camera_fps", "at most 15 (the camera gives 10)", fps)
    s = PanelSettings(enabled, listen, port, pw, fps)
    if enabled and s.login_required and not pw:
        raise ConfigError(cfg.path, "panel.password_hash", f"a password hash where the panel listens on {listen} "
                          "(beyond this machine, commands need a login): python -m app panel hash-password")
    return s


def socket_unit(s: PanelSettings) -> str:
    """systemd/cuttage.socket for this panel, or "" with the panel disabled. systemd listens and hands the
    socket to cuttage.service (the same name: no Sockets= needed), so the service itself never creates an IP
    socket: its unit keeps RestrictAddressFamilies=AF_UNIX AF_CAN and IPAddressDeny=any whatever the panel, and
    who may connect is this unit's IPAddressAllow."""
    if not s.enabled:
        return ""
    ip = ipaddress.ip_address(s.listen)
    allow = "localhost" if s.loopback else (
        "localhost link-local 10.0.0.0/8 172.16.0.0/12 192.168.0.0/16 fc00::/7" if ip.is_private or ip.is_unspecified
        else "any")
    host = f"[{s.listen}]" if ip.version == 6 else s.listen
    return (f"{SOCKET_UNIT_MARK} from [panel] of the cell's configuration: the operator's panel on {host}:{s.port}.\n"
            "[Unit]\nDescription=Cuttage cell: the operator's panel (its listening socket, for cuttage.service)\n"
            "# Started with the service and stopped whenever it stops (by a person, or by exiting for good): a\n"
            "# browser that reconnects must never start a cell that is meant to stand.\nBindsTo=cuttage.service\n\n"
            f"[Socket]\nListenStream={host}:{s.port}\nFileDescriptorName=panel\nNoDelay=yes\n"
            f"IPAddressDeny=any\nIPAddressAllow={allow}\n\n[Install]\nWantedBy=cuttage.service\n")


SOCKET_UNIT_MARK = "# Written by systemd/install.sh"  # a cuttage.socket without it is not ours to remove
