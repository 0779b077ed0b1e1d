"""Libraries shared by the services. Nothing here imports `services`."""
