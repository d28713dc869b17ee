"""The agent worker of the service: serves reset / step requests for many episodes over the bus."""
