"""Below the service: device transports, protocols, gateways and simulators (no service imports)."""
