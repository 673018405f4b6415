"""The MAVLink parameter protocol of a simulated autopilot: PARAM_REQUEST_LIST / _READ / PARAM_SET
answered with PARAM_VALUE, in the flavour's wire encoding (:mod:`sim.autopilot.params`).

Runs on the simulator's real-time thread (``World.poll_io`` dispatches incoming MAVLink between
physics ticks). Knows nothing of the vehicle: a stored value takes effect through the
``on_stored`` callback.
"""

from __future__ import annotations

from collections.abc import Callable

from pymavlink.dialects.v20 import common as mav

from sim.autopilot.params import ParamSpec, decode_wire, encode_wire


def text_field(s: object) -> str:
    """A MAVLink char[] field as text, up to its first NUL."""
    if isinstance(s, bytes | bytearray):
        s = s.decode("ascii", "replace")
    return str(s).split("\x00", 1)[0]


class ParamServer:
    """Serves ``values`` (name -> stored value, shared with the autopilot) as the table ``table``.

    ``send`` sends one MAVLink message; ``on_stored(name)`` runs after a PARAM_SET was stored;
    ``on_rejected(reason)`` after one was refused (unknown name, bad value).
    """

    def __init__(
        self,
        table: dict[str, ParamSpec],
        values: dict[str, float | int],
        *,
        bytewise: bool,
        send: Callable[[object], None],
        on_stored: Callable[[str], None],
        on_rejected: Callable[[str], None],
    ):
        self.table = table
        self.values = values
        self.bytewise = bytewise
        self._send = send
        self._on_stored = on_stored
        self._on_rejected = on_rejected
        self.names = list(table)

    def value_msg(self, name: str):
        spec = self.table[name]
        wire = encode_wire(spec, self.values[name], self.bytewise)
        return mav.MAVLink_param_value_message(
            name.encode(), wire, spec.param_type, len(self.names), self.names.index(name)
        )

    def on_request_list(self, m) -> None:
        for name in self.names:
            self._send(self.value_msg(name))

    def on_request_read(self, m) -> None:
        name = text_field(m.param_id)
        if m.param_index >= 0:
            if m.param_index >= len(self.names):
                return
            name = self.names[m.param_index]
        if name in self.table:
            self._send(self.value_msg(name))

    def on_set(self, m) -> None:
        name = text_field(m.param_id)
        spec = self.table.get(name)
        if spec is None:
            # unknown names get no PARAM_VALUE, as on a real autopilot
            self._on_rejected(f"Unknown parameter {name!r}")
            return
        try:
            value = spec.check(decode_wire(m.param_type, m.param_value, self.bytewise))
        except ValueError as e:
            self._on_rejected(f"Param rejected: {e}")
        else:
            self.values[name] = value
            self._on_stored(name)
        # echo the stored value either way, so the client sees what is in force
        self._send(self.value_msg(name))
