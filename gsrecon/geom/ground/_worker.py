"""Entry point of a cloth worker process (:class:`gsrecon.geom.ground.cloth_pool._ClothWorkers`); not for users."""

from gsrecon.geom.ground.cloth_pool import cloth_worker_loop

if __name__ == "__main__":
    raise SystemExit(cloth_worker_loop())
