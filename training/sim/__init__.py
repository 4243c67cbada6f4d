"""The scripted experts (``experts``) that make demonstrations. The simulator they
drive (environment factory, tasks, camera geometry) is ``clients.sim``."""
