"""Identification without the live loop: the paper's scenarios (``simulate``), recorded logs and CSV
(``replay``) and the service's pipeline on the emulator's physics in simulated time (``emulated``).
"""
