"""A session over real UDP: the emulator as a UDP device, an optional impairment proxy
in between, and the host link. For the tests, the results script and the benchmarks."""

from __future__ import annotations

from dataclasses import dataclass

from amadeo_console.core.engine import Session
from amadeo_console.core.link import LinkConfig, UdpDevice
from amadeo_console.emulator.proxy import Impairment, ImpairmentProxy
from amadeo_console.emulator.server import EmulatorServer
from amadeo_console.tui.sessions import SessionRequest, emulator_for, session_on


@dataclass
class LinkRig:
    server: EmulatorServer
    device: UdpDevice
    session: Session
    proxy: ImpairmentProxy | None

    def close(self) -> None:
        self.device.close()
        if self.proxy is not None:
            self.proxy.stop()
        self.server.stop()


def open_rig(
    req: SessionRequest,
    impairment: Impairment | None = None,
    *,
    proxied: bool = False,
    link: LinkConfig | None = None,
) -> LinkRig:
    """Emulator server (loopback, free port) -> [proxy] -> host link -> session of ``req``.
    With ``impairment`` (or ``proxied``) a proxy seeded with ``req.seed`` sits between."""
    server = EmulatorServer(emulator_for(req), ("127.0.0.1", 0)).start()
    proxy = None
    target = server.address
    if proxied or impairment is not None:
        proxy = ImpairmentProxy(server.address, impairment, seed=req.seed).start()
        target = proxy.address
    device = UdpDevice(*target, req.period_s, config=link)
    return LinkRig(server, device, session_on(device, req, patient_name=req.patient), proxy)
