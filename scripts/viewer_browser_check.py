#!/usr/bin/env python3
"""Drives the built-in viewer in headless Chromium (Debian's /usr/bin/chromium, through
Playwright; no browser is downloaded) against a running PhaseShift server, and checks it:

* the page loads without a console error, a page error, a failed request or an error answer,
  and asks nothing of any origin but the server's;
* it draws one path per movement of the site;
* it lists jobs and shows the site's routing evidence;
* the replay moves agents and draws the signal timeline;
* a prediction asked from the page for AGENT at T returns and draws SAMPLES lines beside the
  recorded truth.

It saves a screenshot in ARTIFACTS (and at --docs-shot when given) and prints a JSON summary.
Exit status 0 when every check passed. tests/viewer.rs runs it.
"""

import argparse
import json
import shutil
import sys
import tempfile
from pathlib import Path

from playwright.sync_api import sync_playwright

CHROMIUM_ARGS = [
    "--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
    "--disable-background-networking", "--disable-component-update", "--disable-sync",
]


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--url", required=True, help="the server, e.g. http://127.0.0.1:8080")
    ap.add_argument("--site", required=True)
    ap.add_argument("--movements", type=int, required=True, help="movement paths the page must draw")
    ap.add_argument("--agent", required=True, help="a vehicle track to predict")
    ap.add_argument("--t", type=float, required=True, help="the moment to predict at, seconds")
    ap.add_argument("--samples", type=int, default=8)
    ap.add_argument("--key", default="", help="an API key for the page's key field")
    ap.add_argument("--artifacts", required=True, help="directory for the screenshot and the summary")
    ap.add_argument("--docs-shot", help="also copy the screenshot here (docs/viewer.png)")
    ap.add_argument("--chromium", default="/usr/bin/chromium")
    args = ap.parse_args()

    artifacts = Path(args.artifacts)
    artifacts.mkdir(parents=True, exist_ok=True)
    problems: list[str] = []
    summary: dict = {}
    profile = tempfile.mkdtemp(prefix="phaseshift-viewer-profile-")
    try:
        with sync_playwright() as p:
            context = p.chromium.launch_persistent_context(
                profile, executable_path=args.chromium, headless=True, args=CHROMIUM_ARGS,
                viewport={"width": 1600, "height": 1000},
            )
            page = context.new_page()
            page.on("console", lambda m: m.type == "error" and problems.append(f"console error: {m.text}"))
            page.on("pageerror", lambda e: problems.append(f"page error: {e}"))
            page.on("requestfailed", lambda r: problems.append(f"request failed: {r.url} ({r.failure})"))
            page.on("response", lambda r: r.status >= 400 and problems.append(f"{r.status} from {r.url}"))
            page.on("request", lambda r: r.url.startswith(args.url) or r.url.startswith("data:")
                    or problems.append(f"request to another origin: {r.url}"))

            try:
                page.goto(f"{args.url}/viewer?key={args.key}&site={args.site}&t={args.t}", wait_until="load")
                timeout = 60_000
                page.wait_for_function("n => document.querySelectorAll('#movements path.movement').length === n",
                                       arg=args.movements, timeout=timeout)
                summary["movement_paths"] = page.locator("#movements path.movement").count()
                summary["stop_lines"] = page.locator("#stop-lines line").count()
                page.wait_for_function("() => document.querySelectorAll('#routing .decision').length > 0", timeout=timeout)
                summary["routing_decisions"] = page.locator("#routing .decision").count()
                page.wait_for_function("() => document.querySelectorAll('#jobs tr.job').length > 0", timeout=timeout)
                summary["jobs_listed"] = page.locator("#jobs tr.job").count()

                # The replay at T: the agent is on the map and in the list.
                page.wait_for_function("id => !!document.querySelector(`#agent option[value='${id}']`)",
                                       arg=args.agent, timeout=timeout)
                summary["agents_at_t"] = page.locator("#agents circle.agent").count()
                summary["timeline_rects"] = page.locator("#timeline rect").count()
                page.select_option("#agent", args.agent)
                page.fill("#samples", str(args.samples))
                page.click("#predict")
                page.wait_for_function("n => document.querySelectorAll('#fan polyline.fan-sample').length === n",
                                       arg=args.samples, timeout=timeout)
                summary["fan_lines"] = page.locator("#fan polyline.fan-sample").count()
                summary["truth_lines"] = page.locator("#truth polyline.truth").count()
                summary["fan_colours"] = len(set(page.eval_on_selector_all(
                    "#fan polyline.fan-sample", "ls => ls.map(l => l.getAttribute('stroke'))")))
                summary["predict_status"] = page.text_content("#predict-status")
                shot = artifacts / "viewer.png"
                page.screenshot(path=str(shot), full_page=True)
                summary["screenshot"] = str(shot)

                # Playing moves the replay's clock.
                before = float(page.input_value("#t-input"))
                page.click("#play")
                page.wait_for_timeout(1500)
                page.click("#play")
                summary["replay_advanced_s"] = round(float(page.input_value("#t-input")) - before, 2)
            except Exception as e:  # a wait that timed out, a click that found nothing
                problems.append(f"{type(e).__name__}: {e}")
                page.screenshot(path=str(artifacts / "failure.png"), full_page=True)
            context.close()
    finally:
        shutil.rmtree(profile, ignore_errors=True)

    if summary.get("truth_lines") != 1:
        problems.append(f"expected one truth line, drew {summary.get('truth_lines')}")
    if summary.get("agents_at_t", 0) < 1:
        problems.append("no agent drawn at t")
    if summary.get("timeline_rects", 0) < 1:
        problems.append("no signal timeline drawn")
    if summary.get("replay_advanced_s", 0) <= 0:
        problems.append("playing did not move the replay's clock")
    if args.docs_shot and not problems:
        shutil.copyfile(artifacts / "viewer.png", args.docs_shot)
    summary["problems"] = problems
    (artifacts / "summary.json").write_text(json.dumps(summary, indent=2) + "\n")
    print(json.dumps(summary))
    return 1 if problems else 0


if __name__ == "__main__":
    sys.exit(main())
