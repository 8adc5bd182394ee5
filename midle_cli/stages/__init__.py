"""Pipeline stages: each wires the core to the artifact store; no argv, printing or exits."""
