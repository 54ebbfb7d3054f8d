"""Identification without the live loop: the paper's scenarios (``simulate``), recorded logs and CSV
(``replay``: what it reads in ``replay_input``, its result folder in ``replay_results``, many logs
at once in ``batch``, its dashboard in ``dashboard``) and the service's pipeline on the emulator's
physics in simulated time (``emulated``).
"""
