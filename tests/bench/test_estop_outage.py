"""An E-STOP pressed while the link is down: refused at once with the reason, latched, and
sent to the OBC the moment the link is back (the engine never leaves an OBC unlatched while
the operator's screen says latched)."""

from __future__ import annotations

import pytest

import protocol as p
from bench.errors import LinkError
from bench.runner import BenchSession, SessionOptions

pytestmark = pytest.mark.e2e


def test_an_estop_pressed_during_an_outage_reaches_the_obc_when_the_link_is_back(sim_obc, tmp_path):
    # by its link's path: the pty that comes back may have another number (another test's
    # emulator can take the old one meanwhile)
    obc = sim_obc("--disconnect-after", "1.5", "--outage-s", "2", link=tmp_path / "obc")
    events: list[tuple[str, str]] = []
    options = SessionOptions(port=obc.port, out_dir=tmp_path)
    with BenchSession(options, on_event=lambda kind, text: events.append((kind, text))) as session:
        client = session.client
        client.wait_for_status(lambda s: s.connected and s.state == p.ObcState.DISARMED, 10)
        client.wait_for_status(lambda s: not s.connected, 10)
        with pytest.raises(LinkError, match="down"):
            session.link.estop(operator="pressed during the outage").result(2.0, "E-STOP")
        client.wait_for_status(lambda s: s.estop_latched, 5)  # the reply may come first
        try:
            back = client.wait_for_status(lambda s: s.connected and s.state == p.ObcState.ESTOP, 15)
        except LinkError as error:
            raise AssertionError(f"{error}; events {events}") from error
        assert back.estop_latched
        client.wait_for_status(lambda _s: any(k == "estop_resent" for k, _t in events), 5)
        kinds = [kind for kind, _text in events]
        assert (
            kinds.index("estop_unsent") < kinds.index("reconnected") < kinds.index("estop_resent")
        ), events
        session.link.reset()
        client.wait_for_status(lambda s: s.state == p.ObcState.DISARMED, 5)
