"""One module per noun or command family; each defines ``register(app)``."""
