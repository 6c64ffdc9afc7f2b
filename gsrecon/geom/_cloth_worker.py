"""Entry point of a cloth worker process (``gsrecon.geom.ground._ClothWorkers``); not for users."""

from gsrecon.geom.ground import _cloth_worker

if __name__ == "__main__":
    raise SystemExit(_cloth_worker())
