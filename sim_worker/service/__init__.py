"""The sim worker of the service: leases pulled over the bus, episodes run against remote agent workers, results delivered."""
