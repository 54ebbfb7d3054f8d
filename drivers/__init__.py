"""The drive protocols: one driver module per protocol, over one lifecycle (estimation is not here).

Public surface: :class:`~drivers.base.Drive` with its lifecycle and what a ``read()`` returns
(``base``; the frames' sending, receiving and accounting in ``frame_link``), the table of
protocols (``protocols``), the drivers (``pme1r``, ``odrive`` with ODrive's CANSimple frames in
``odrive_cansimple``, ``cia402`` with its setup, SDO, PDO, state and options modules), the errors
(``errors``), opening a bus (``bus``) and one bus shared by several drives (``shared_bus``).
"""
