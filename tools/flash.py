"""``pneumohil flash``: download a table image into a running controller over UDS on ISO-TP.

udsoncan is the client and can-isotp the transport: programming session, security access
(seed and key), RequestDownload, TransferData, RequestTransferExit, RoutineControl 0xFF01
(check and activate), ECUReset.  A negative response raises :class:`FlashFailed` with its NRC.
The key is the HMAC of the seed with the device's secret (:mod:`firmware_sim.security`).
"""
from __future__ import annotations

import logging

import dbc
from dbc.errors import FlashError
from firmware_sim.table import FLASH_ADDRESS, unpack
from firmware_sim.uds import CHECK_ROUTINE, DEFAULT_SECRET, ISOTP_MAX_FRAME, REQUEST_ID, RESPONSE_ID, key_from_seed

__all__ = ["FlashFailed", "flash_image"]

log = logging.getLogger(__name__)


class FlashFailed(FlashError):
    """A download the controller refused (``nrc``: its negative response code) or did not answer
    (``nrc`` None); ``step`` names the UDS step."""

    def __init__(self, step: str, nrc: int | None, message: str):
        self.step, self.nrc = step, nrc
        super().__init__(f"{step}: {message}")


def flash_image(image: bytes, bus_cfg: dbc.BusConfig | None = None, *, secret: bytes = DEFAULT_SECRET,
                timeout: float = 2.0, progress=None, reset: bool = True, check: bool = True) -> dict:
    """Download ``image``; returns what was done.  Refuses a malformed image before any traffic."""
    import isotp
    import udsoncan
    from udsoncan.client import Client
    from udsoncan.connections import PythonIsoTpConnection
    from udsoncan.exceptions import NegativeResponseException, TimeoutException
    if check:
        unpack(image)   # never send what the controller would refuse anyway (with check=False we do)
    bus = dbc.open_bus(bus_cfg or dbc.BusConfig())
    addr = isotp.Address(isotp.AddressingMode.Normal_11bits, txid=REQUEST_ID, rxid=RESPONSE_ID)
    stack = isotp.CanStack(bus, address=addr, params={"stmin": 0, "blocksize": 0, "tx_padding": 0x00,
                                                      "max_frame_size": ISOTP_MAX_FRAME, "rx_flowcontrol_timeout": 2000,
                                                      "rx_consecutive_frame_timeout": 2000})
    conn = PythonIsoTpConnection(stack)
    config = dict(udsoncan.configs.default_client_config)
    config.update({"security_algo": lambda level, seed, params: key_from_seed(seed, params),
                   "security_algo_params": secret, "request_timeout": timeout, "p2_timeout": timeout,
                   "p2_star_timeout": timeout * 2, "use_server_timing": False})
    step = "connect"
    done = {"bytes": len(image), "blocks": 0}
    try:
        with Client(conn, config=config) as client:
            step = "programming session"
            client.change_session(udsoncan.services.DiagnosticSessionControl.Session.programmingSession)
            step = "security access"
            client.unlock_security_access(1)
            step = "request download"
            loc = udsoncan.MemoryLocation(address=FLASH_ADDRESS, memorysize=len(image), address_format=32,
                                          memorysize_format=32)
            resp = client.request_download(loc)
            block = max(8, (resp.service_data.max_length or 1026) - 2)
            step = "transfer data"
            seq = 1
            for off in range(0, len(image), block):
                client.transfer_data(seq, image[off:off + block])
                seq = (seq + 1) & 0xFF
                done["blocks"] += 1
                if progress:
                    progress(min(block, len(image) - off))
            step = "request transfer exit"
            client.request_transfer_exit()
            step = "check routine"
            r = client.start_routine(CHECK_ROUTINE)
            done["check_status"] = r.service_data.routine_status_record[:1].hex() if r.service_data else ""
            if reset:
                step = "ecu reset"
                client.ecu_reset(udsoncan.services.ECUReset.ResetType.hardReset)
    except NegativeResponseException as e:
        nrc = e.response.code
        raise FlashFailed(step, nrc, f"negative response 0x{nrc:02X} {e.response.code_name}") from None
    except TimeoutException as e:
        raise FlashFailed(step, None, f"no answer from the controller ({e})") from None
    finally:
        bus.shutdown()
    return done
