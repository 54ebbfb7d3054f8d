"""The bodies of ``pieso-hil``'s own commands, a module each: ``simulate``, ``run`` and ``replay``
(each a ``main(args) -> exit code``); :mod:`pieso_hil.cli` builds their parsers.
"""
