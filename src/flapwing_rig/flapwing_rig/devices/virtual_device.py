"""Virtual backend (``device.backend: virtual``): the emulated rig, in this process.

``open()`` starts a :class:`~flapwing_rig.devices.pty_bridge.RigBridge` that paces a
:class:`~flapwing_rig.devices.virtual_rig.VirtualRig` in real time, and connects to it through a
pseudo-terminal with pyserial (transport 'pty', the default: the serial code path) or through a
socketpair (transport 'socketpair'). ``close()`` stops the bridge; the rig object (its physics
and firmware state) survives, so ``close()``/``open()`` behaves like unplugging and replugging
the cable: the firmware stops the motor on the link loss and announces itself with a HELLO on
the new link.
"""

from __future__ import annotations

import select
import socket
from pathlib import Path
from typing import TYPE_CHECKING

from flapwing_rig.devices.base import StreamingDevice, Transport
from flapwing_rig.devices.load_model import HarmonicLoadModel, LoadModel, TableLoadModel
from flapwing_rig.devices.pty_bridge import RigBridge
from flapwing_rig.devices.serial_device import SerialTransport
from flapwing_rig.devices.virtual_rig import VirtualRig
from flapwing_rig.errors import ConfigError, DeviceLostError, DeviceOpenError, DeviceTimeoutError

if TYPE_CHECKING:
    from flapwing_rig.devices.config import DeviceConfig

__all__ = ['SocketTransport', 'VirtualDevice', 'make_load_model']


class SocketTransport:
    """A connected stream socket as a :class:`~flapwing_rig.devices.base.Transport`.

    Args:
        sock: Connected socket (e.g. one end of ``socket.socketpair()``).
        read_timeout_s: Longest wait of one read [s].
        write_timeout_s: Longest wait of one write [s].
    """

    def __init__(
        self, sock: socket.socket, *, read_timeout_s: float = 0.005, write_timeout_s: float = 0.05
    ) -> None:
        self._sock = sock
        self._read_timeout = read_timeout_s
        self._write_timeout = write_timeout_s
        sock.setblocking(False)

    def read(self, max_bytes: int) -> bytes:
        """See :meth:`Transport.read`."""
        try:
            ready, _, _ = select.select([self._sock], [], [], self._read_timeout)
            if not ready:
                return b''
            data = self._sock.recv(max_bytes)
        except BlockingIOError:
            return b''
        except (OSError, ValueError) as err:
            msg = f'socket: {err}'
            raise DeviceLostError(msg) from err
        if not data:
            msg = 'socket: end of stream (peer closed the link)'
            raise DeviceLostError(msg)
        return data

    def write(self, data: bytes) -> None:
        """See :meth:`Transport.write`."""
        view = memoryview(data)
        while view:
            try:
                _, ready, _ = select.select([], [self._sock], [], self._write_timeout)
                if not ready:
                    msg = f'socket: write of {len(data)} bytes timed out'
                    raise DeviceTimeoutError(msg)
                n = self._sock.send(view)
            except BlockingIOError:
                continue
            except (OSError, ValueError) as err:
                if isinstance(err, DeviceTimeoutError):
                    raise
                msg = f'socket: {err}'
                raise DeviceLostError(msg) from err
            view = view[n:]

    def cancel_read(self) -> None:
        """Reads time out by themselves (read_timeout_s); nothing to wake."""

    def close(self) -> None:
        """See :meth:`Transport.close`."""
        self._sock.close()


def make_load_model(spec: str) -> LoadModel:
    """Load model from its ``device.virtual.load_model`` name.

    Args:
        spec: ``'harmonic'``; ``'core'`` (the model core's default parameters) or
            ``'core:PARAMS.yaml'`` (a flapwing_sim parameter file, e.g. an effective parameter
            set); or a path to a table saved by :meth:`TableLoadModel.save`.

    Raises:
        ConfigError: Unknown name or missing file.
    """
    if spec == 'harmonic':
        return HarmonicLoadModel()
    if spec == 'core':
        return TableLoadModel.from_core()
    if spec.startswith('core:'):
        from flapwing_sim.core.params import load_params

        params_file = Path(spec.removeprefix('core:'))
        if not params_file.is_file():
            msg = f'device.virtual.load_model={spec!r}: no parameter file {str(params_file)!r}'
            raise ConfigError(msg)
        return TableLoadModel.from_core(load_params(params_file))
    path = Path(spec)
    if path.suffix == '.npz' and path.is_file():
        return TableLoadModel.load(path)
    msg = (
        f"device.virtual.load_model={spec!r} is not 'harmonic', 'core', 'core:FILE.yaml' or an "
        'existing .npz file'
    )
    raise ConfigError(msg)


class VirtualDevice(StreamingDevice):
    """The emulated rig as a device.

    Args:
        rig: The emulated device (default: a new :class:`VirtualRig` with default config).
        transport: ``'pty'`` or ``'socketpair'``.
        batch_s: Pacing period of the rig thread [s].
        link_path: Optional stable symlink to the pty slave.
        read_timeout_s: Reader batching latency bound [s].
        write_timeout_s: Write timeout [s].
        queue_size: Frame queue bound.
    """

    BACKEND = 'virtual'

    def __init__(
        self,
        rig: VirtualRig | None = None,
        *,
        transport: str = 'pty',
        batch_s: float = 0.004,
        link_path: str | Path | None = None,
        read_timeout_s: float = 0.005,
        write_timeout_s: float = 0.05,
        queue_size: int = 8192,
    ) -> None:
        super().__init__(queue_size=queue_size)
        self.rig = rig if rig is not None else VirtualRig()
        self.transport = transport
        self.batch_s = batch_s
        self.link_path = link_path
        self.read_timeout_s = read_timeout_s
        self.write_timeout_s = write_timeout_s
        self._bridge: RigBridge | None = None
        self._port = ''

    @classmethod
    def from_config(
        cls, config: DeviceConfig, *, load_model: LoadModel | None = None, **_: object
    ) -> VirtualDevice:
        """Build from the ``device.*`` configuration.

        Args:
            config: Device configuration (``config.virtual`` is used).
            load_model: Overrides ``device.virtual.load_model`` (e.g. a table built once).
        """
        v = config.virtual
        model = load_model if load_model is not None else make_load_model(v.load_model)
        return cls(
            VirtualRig(v.rig, model),
            transport=v.transport,
            batch_s=v.batch_s,
            link_path=v.link_path or None,
            read_timeout_s=config.read_timeout_s,
            write_timeout_s=config.write_timeout_s,
            queue_size=config.queue_size,
        )

    @property
    def port(self) -> str:
        """Pty slave path (or symlink), or 'socketpair'."""
        return self._port or ('socketpair' if self.transport == 'socketpair' else '')

    @property
    def bridge(self) -> RigBridge | None:
        """The running bridge (for fault injection: ``device.bridge.disconnect()``)."""
        return self._bridge

    def disconnect(self) -> float:
        """Virtual cable pull; returns ``time.monotonic()`` of the disconnect."""
        if self._bridge is None:
            msg = 'virtual device is not open'
            raise DeviceLostError(msg)
        return self._bridge.disconnect()

    def _open_transport(self) -> Transport:
        bridge = RigBridge(
            self.rig, transport=self.transport, batch_s=self.batch_s, link_path=self.link_path
        )
        try:
            path = bridge.start()
            if self.transport == 'pty':
                transport: Transport = SerialTransport(
                    path,
                    read_timeout_s=self.read_timeout_s,
                    write_timeout_s=self.write_timeout_s,
                    exclusive=True,
                )
            else:
                transport = SocketTransport(
                    bridge.host_socket(),
                    read_timeout_s=self.read_timeout_s,
                    write_timeout_s=self.write_timeout_s,
                )
        except (DeviceOpenError, OSError) as err:
            bridge.stop()
            msg = f'virtual rig could not be started ({self.transport}): {err}'
            raise DeviceOpenError(msg) from err
        self._bridge = bridge
        self._port = path or 'socketpair'
        return transport

    def _after_close(self) -> None:
        if self._bridge is not None:
            self._bridge.stop()
            self._bridge = None
