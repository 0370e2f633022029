"""A QA report in headless Chromium: does it stay usable at the size of the whole dataset?

    .venv/bin/python bench/report_browser.py --report /tmp/rehfull/360v.zarr.report   # e.g. the full rehearsal's
    .venv/bin/python bench/report_browser.py --smoke     # a 1-building rehearsal's report (a test runs it)

Opens the index page (time to its load event and to every image decoded), checks it for console
errors, failed loads and broken images, sorts the buildings table by its "views" column both ways
(time per sort, and whether the order is right), checks that every link of the index to a file of the
report points at a file that exists, then opens the building pages of the largest and the smallest
building the same way. Last line: JSON with every figure and `usable` (no error, no broken image or
link, sorting right). Uses the tests' DevTools driver (tests/helpers/chromium.py); where no Chromium
is found it says so and the JSON has usable null.
"""
from __future__ import annotations

import argparse
import json
import re
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tests"))  # helpers.chromium


def _open(browser, path: Path) -> dict:
    t0 = time.perf_counter()
    res = browser.open(path.as_uri())  # load event, then every image decoded (helpers.chromium.CHECK_JS)
    res["open_s"] = time.perf_counter() - t0
    return res


def check_report(report: Path, exe: str, work: Path) -> dict:
    from helpers import chromium

    index = report / "index.html"
    out: dict = {"report": str(report), "index_bytes": index.stat().st_size}
    with chromium.Browser(exe, work / "profile", timeout=300) as browser:
        res = _open(browser, index)
        browser.screenshot(work / "index.png")
        local = [h.split("#")[0] for h in res["links"] if not re.match(r"^[a-z]+:", h) and h.split("#")[0]]
        missing = sorted({h for h in local if not (report / h).is_file()})
        sort = browser.evaluate(chromium.SORT_BY_VIEWS_JS)
        out.update({"index_open_s": round(res["open_s"], 2), "index_images": res["images"],
                    "index_broken": res["broken"], "index_errors": res["errors"], "index_links": len(local),
                    "missing_links": missing, "rows": sort["rows"],
                    "sort_ms": round(max(sort["asc_ms"], sort["desc_ms"]), 1),
                    "sort_right": sort["asc"] == sorted(sort["asc"]) and sort["desc"] == sorted(sort["desc"], reverse=True)})
        pages = sorted({h for h in local if h.startswith("b/") and h.endswith(".html")},
                       key=lambda h: (report / h).stat().st_size)
        out["building_pages"] = []
        for h in ([pages[-1], pages[0]] if len(pages) > 1 else pages):
            page = _open(browser, report / h)
            out["building_pages"].append({"page": h, "bytes": (report / h).stat().st_size,
                                          "open_s": round(page["open_s"], 2), "images": page["images"],
                                          "broken": page["broken"], "errors": page["errors"]})
    pages_ok = all(not p["broken"] and not p["errors"] for p in out["building_pages"])
    out["usable"] = bool(not out["index_errors"] and not out["index_broken"] and not missing and out["sort_right"]
                         and pages_ok and out["building_pages"])
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--report", type=Path, help="the report folder (holds index.html)")
    ap.add_argument("--smoke", action="store_true", help="a 1-building rehearsal's report: the form only")
    args = ap.parse_args(argv)
    from helpers import chromium

    with tempfile.TemporaryDirectory(prefix="v360-report-browser-") as tmp:
        work = Path(tmp)
        report = args.report
        if args.smoke:
            r = subprocess.run([sys.executable, str(ROOT / "bench" / "rehearsal.py"), "--smoke", "--work", str(work)],
                               capture_output=True, text=True)
            if r.returncode != 0:
                raise SystemExit(f"rehearsal --smoke failed:\n{r.stderr[-3000:]}")
            report = work / "360v.zarr.report"
        if report is None or not (report / "index.html").is_file():
            raise SystemExit(f"{report}: no index.html there (give --report, the report folder)")
        exe, why = chromium.find_or_install_chromium(timeout_s=900)
        if exe is None:
            print(f"no Chromium: {why}")
            print(json.dumps({"smoke": bool(args.smoke), "usable": None, "why": why}))
            return 0
        out = check_report(report, exe, work)
    print(f"index {out['index_bytes'] / 1e3:.0f} kB, {out['rows']} buildings: opened in {out['index_open_s']} s "
          f"({out['index_images']} images, {len(out['index_broken'])} broken, {len(out['index_errors'])} errors); "
          f"sort {out['sort_ms']} ms ({'right' if out['sort_right'] else 'WRONG'}); {out['index_links']} links, "
          f"{len(out['missing_links'])} missing")
    for p in out["building_pages"]:
        print(f"  {p['page']}: {p['bytes'] / 1e3:.0f} kB, opened in {p['open_s']} s, {p['images']} images, "
              f"{len(p['broken'])} broken, {len(p['errors'])} errors")
    print(json.dumps({"smoke": bool(args.smoke), **out}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
