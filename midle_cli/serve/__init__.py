"""Teaching a person live: `midle serve` runs a policy's robot for people, one session each, over WebSocket, stdio or ROS 2.

``protocol`` decodes and checks every message; ``robot`` builds a session's robot exactly as `midle evaluate`
does; ``session`` runs one person's session (belief online, safety clamp, watchdog, pause/resume/stop,
recording); ``server`` carries sessions over WebSocket and stdio; ``ros2`` over Zenoh with CDR payloads;
``drive`` is a simulated participant that plays sessions against a server. The client a lab embeds in its
robot code is ``midle_cli.client``.
"""
