"""python -m services.near_expert: the near-range helipad expert service."""
from services.expert.node import entry

if __name__ == "__main__":
    entry("near")
