"""The emulated rig: drives on a CAN bus with plants behind them (the observer is not here).

Public surface: :class:`~sim.emulator.Emulator` (the discrete-event loop) over the shared drive
state machine (``drive_state``) and a protocol personality (``personalities``); the plants
(``plant``, ``pme1r``) and a real drive's effects (``nonideal``), fault injection (``faults``),
several drives on one bus (``rig``), the emulator's config (``config``) and ``pieso-sim``
(``__main__``).
"""
