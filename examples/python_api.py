"""The Python API in one script: a paired comparison, a recorded session, its report.

    python examples/python_api.py [FOLDER]     # the recording goes to FOLDER (default: a
                                               # temporary folder, removed afterwards)

Everything runs on the bundled emulator, seeded; ``docs/python.md`` says what each call
takes and returns.
"""

from __future__ import annotations

import sys
import tempfile
from pathlib import Path

from amadeo_console.core.recording import read_recording
from amadeo_console.core.report import report
from amadeo_console.core.variants import Variant
from amadeo_console.emulator.patient import preset
from amadeo_console.tui.compare import MEASURES, TRACKING, compare
from amadeo_console.tui.sessions import SessionRequest, build_recorded_session


def main(folder: Path) -> None:
    severe = preset("severe")
    print(f"severe: strength {severe.strength_n} N, thumb to little")
    # rlnn+assist against pid+shared, 3 paired seeds of 5 s on two patients.
    result = compare(
        ["mild", "severe"],
        [Variant.parse("rlnn+assist")],
        baseline=Variant.parse("pid+shared"),
        seeds=3,
        duration_s=5.0,
    )
    tracking = MEASURES.index(TRACKING)
    for patient in result.patients:
        d = result.difference(patient, "rlnn+assist", tracking)
        print(
            f"{patient}: tracking rlnn+assist - pid+shared {d.mean:+.3f} mm "
            f"[{d.low:+.3f}, {d.high:+.3f}]"
        )

    # One recorded session (sim device), then the clinical report of its file.
    session = build_recorded_session(
        SessionRequest(patient="moderate", duration_s=5.0, seed=1), folder, "P-0001"
    )
    summary = session.run()
    assert summary.recording is not None
    path = Path(str(summary.recording["path"]))
    clinical = report(read_recording(path))
    print(f"recorded {path.name}: {clinical.steps} periods, complete={clinical.complete}")
    for finger in clinical.fingers:
        print(
            f"  {finger.name}: active ROM {finger.active_rom_mm:.1f} mm, "
            f"{finger.repetitions} repetitions"
        )


if __name__ == "__main__":
    if len(sys.argv) > 1:
        main(Path(sys.argv[1]))
    else:
        with tempfile.TemporaryDirectory() as tmp:
            main(Path(tmp))
