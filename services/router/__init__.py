"""Router: a Zenoh router for deployed runs, with the run's access control."""
