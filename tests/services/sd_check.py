"""MetaDrive's own check of exported scenarios, run by the MetaDrive virtualenv's Python (``make
metadrive``: ``.venv-metadrive``, apart from the project's, whose OpenCV its ``opencv-python`` would
replace). It imports nothing of ours.

    .venv-metadrive/bin/python tests/services/sd_check.py <folder>

Every ``sd_*.pkl`` of the folder through ``ScenarioDescription.sanity_check`` (native dicts, valid
masks checked), and the folder through ScenarioNet's ``read_dataset_summary``; prints one JSON line
per scenario, exits 1 on the first failure with its message.
"""

import json
import pickle
import sys
from pathlib import Path

from metadrive.scenario.scenario_description import ScenarioDescription
from metadrive.scenario.utils import read_dataset_summary


def main(folder: Path) -> int:
    _, ids, _ = read_dataset_summary(folder)
    files = sorted(folder.glob("sd_*.pkl"))
    if sorted(ids) != [f.name for f in files]:
        print(f"the dataset summary lists {sorted(ids)}, the folder holds {[f.name for f in files]}")
        return 1
    for path in files:
        with path.open("rb") as file:
            scenario = pickle.load(file)
        try:
            ScenarioDescription.sanity_check(scenario, check_self_type=True, valid_check=True)
        except AssertionError as err:
            print(f"{path.name}: sanity_check failed: {err}")
            return 1
        print(
            json.dumps({"file": path.name, "length": scenario["length"], "tracks": len(scenario["tracks"])})
        )
    return 0


if __name__ == "__main__":
    sys.exit(main(Path(sys.argv[1])))
