"""VehicleLink without a vehicle: its waits end when cancelled."""

import asyncio
from utm4d.vehicle_link import VehicleLink


async def test_a_cancelled_wait_for_ends_even_while_telemetry_streams():
    """Cancelling a wait (e.g. the flight's owner gives up) ends it at once, also when the
    cancellation lands as a telemetry update wakes the wait; Python 3.11's asyncio.wait_for lost
    such a cancellation and the wait then never ended."""
    link = VehicleLink("udpin://127.0.0.1:14540", name="t")
    loop = asyncio.get_running_loop()
    for delay_steps in range(40):
        w = asyncio.create_task(link.wait_for(lambda: False, 60.0))
        for _ in range(3 + delay_steps % 7):
            await asyncio.sleep(0)

        def both():
            link._changed.set()
            w.cancel()
        for _ in range(delay_steps % 5):
            loop.call_soon(link._changed.set)
        loop.call_soon(both)
        done, _ = await asyncio.wait({w}, timeout=1.0)
        assert w in done, f"wait not ended 1 s after its cancellation (try {delay_steps})"
        assert w.cancelled()
