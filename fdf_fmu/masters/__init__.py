"""Masters: what runs a flight through the detector and returns a FlightResult.

* :mod:`.inprocess` — the runtime kernel in this process (the reference);
* :mod:`.fmpy_master` — the plant and filter FMUs under an fmpy loop;
* :mod:`.ssp` — the connected system as an SSP package;
* :mod:`.libcosim` — the same system under libcosim.
"""
