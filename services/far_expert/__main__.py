"""python -m services.far_expert: the far-range helipad expert service."""
from services.expert.node import entry

if __name__ == "__main__":
    entry("far")
