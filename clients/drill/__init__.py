"""``dgp drill``: exercises that try to break a running stack and report what held.

Each drill prints what it tried and, claim by claim, whether it held, with the figures it
measured; ``--json`` writes the same as a :class:`clients.drill.report.DrillReport`. Drills talk
to a stack on this machine (loopback only): ``dgp up`` in another terminal, or compose's
published router. See docs/reliability.md for the promises they check and their latest figures.
"""
