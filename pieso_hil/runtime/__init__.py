"""The live service: lifecycle, the loop on absolute deadlines, safety, result documents, status.

Public surface: :class:`~pieso_hil.runtime.service.Service` (``service``), the deadline clock
(``clock``), the safety monitor (``safety``), atomic result files (``results``) and the terminal
status line (``status``). Frame layouts belong to ``drivers``; the math to ``pieso_hil.core``.
"""
