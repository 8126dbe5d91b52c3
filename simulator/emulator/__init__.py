"""Emulated Crazyflies that the real cflib connects to over ``udp://``.

One process emulates every drone of a ``crazyflies.toml`` whose URI is ``udp://host:port``.
Each drone answers CRTP on its port as the firmware would for what cflib 0.1.34 and the radio
bridge use (link control, platform, param and log TOCs, log blocks, memory count, commander,
generic commander, high-level commander, localization, supervisor), flies a simple model of
the firmware's commander (priorities, watchdog, emergency stop) at ~100 Hz on the wall clock,
publishes its true position as a mocap ``Pose`` on the bus, and writes every decoded packet,
phase change and 10 Hz state to a JSON-lines record (``--record``). See docs/emulator.md.

Modules, by concern: ``config`` (drones, ports, options), ``firmware`` (the commander: setpoint
priorities, watchdogs, high-level commander, emergency stop), ``flight_model`` (the point mass
under the firmware's position controller), ``service`` (the CRTP services cflib talks to),
``emulator`` (sockets, flight loop, mocap poses on the bus), ``record`` (the JSON-lines record),
``crtp`` (packet codecs), ``cli`` (``swarm emulator``).
"""
