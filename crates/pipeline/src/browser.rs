//! The run report opened in a real headless browser (Chromium): does it load
//! without errors, does every picture and video it names exist and decode,
//! does anything run off a 1200-pixel window; and a screenshot of it.

use anyhow::{bail, Context, Result};
use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};
use std::process::Command;

/// The window the report is judged in (a laptop's browser).
pub const WINDOW_WIDTH: u32 = 1200;

/// What the browser saw.
#[derive(Debug, Clone, Default, Serialize, Deserialize)]
pub struct ReportCheck {
    pub images: usize,
    pub videos: usize,
    /// Errors the page raised: scripts, console.error, resources that failed to load.
    pub errors: Vec<String>,
    /// Images that did not decode.
    pub broken_images: Vec<String>,
    /// Videos the browser could not read the metadata of.
    pub broken_videos: Vec<String>,
    /// Elements whose right edge is past the window's.
    pub too_wide: Vec<String>,
    /// `src` attributes that name no file beside the report.
    pub missing_files: Vec<String>,
    /// The page's full height, in CSS pixels.
    pub height: u32,
}

impl ReportCheck {
    /// One line per problem; empty when the report is fine.
    pub fn problems(&self) -> Vec<String> {
        let mut p = Vec::new();
        let mut add = |what: &str, v: &[String]| {
            if !v.is_empty() {
                p.push(format!("{what}: {}", v.join(", ")));
            }
        };
        add("errors", &self.errors);
        add("images that do not decode", &self.broken_images);
        add("videos that do not load", &self.broken_videos);
        add(&format!("wider than a {WINDOW_WIDTH} px window"), &self.too_wide);
        add("files it names that do not exist", &self.missing_files);
        p
    }
}

/// Chromium: `$VPDD_CHROMIUM`, else the first of chromium, chromium-browser, google-chrome on the PATH.
pub fn find_chromium() -> Option<PathBuf> {
    if let Some(p) = std::env::var_os("VPDD_CHROMIUM") {
        return Some(PathBuf::from(p));
    }
    let path = std::env::var_os("PATH")?;
    ["chromium", "chromium-browser", "google-chrome"]
        .iter()
        .flat_map(|name| std::env::split_paths(&path).map(move |d| d.join(name)))
        .find(|p| p.is_file())
}

/// Collects errors from the first moment, and once everything has loaded
/// writes what it found into the page as JSON, for `--dump-dom` to carry out.
const PROBE: &str = r#"<script>
window.__vpddErrors = [];
window.addEventListener('error', e => {
  const t = e.target;
  window.__vpddErrors.push(t && t !== window && (t.src || t.currentSrc) ? 'failed to load ' + (t.getAttribute('src') || t.currentSrc) : String(e.message));
}, true);
const __vpddConsoleError = console.error;
console.error = (...a) => { window.__vpddErrors.push(a.join(' ')); __vpddConsoleError(...a); };
window.addEventListener('load', () => setTimeout(() => {
  const w = document.documentElement.clientWidth;
  const name = e => e.tagName.toLowerCase() + (e.getAttribute('src') ? ' ' + e.getAttribute('src') : '');
  const r = {
    images: document.images.length,
    videos: document.querySelectorAll('video').length,
    errors: window.__vpddErrors,
    broken_images: [...document.images].filter(i => !i.complete || i.naturalWidth === 0).map(i => i.getAttribute('src')),
    broken_videos: [...document.querySelectorAll('video')].filter(v => v.error || v.readyState < 1).map(v => v.getAttribute('src')),
    too_wide: [...document.body.querySelectorAll('*')].filter(e => e.id !== 'vpdd-check' && e.getBoundingClientRect().right > w + 1).map(name),
    missing_files: [],
    height: Math.ceil(document.documentElement.scrollHeight),
  };
  const p = document.createElement('pre');
  p.id = 'vpdd-check';
  p.textContent = JSON.stringify(r);
  document.body.appendChild(p);
}, 500));
</script>
"#;

fn headless(chromium: &Path) -> Command {
    let mut c = Command::new(chromium);
    // No sandbox: CI and containers run as root, where Chromium's sandbox refuses to start.
    c.args([
        "--headless",
        "--no-sandbox",
        "--disable-gpu",
        "--hide-scrollbars",
        "--mute-audio",
        "--autoplay-policy=no-user-gesture-required",
    ]);
    c
}

/// The `src` values of `html`'s img and video tags.
fn sources(html: &str) -> Vec<String> {
    html.split("src=\"").skip(1).filter_map(|rest| rest.split('"').next()).map(|s| s.replace("&amp;", "&")).collect()
}

/// Opens `report` in headless Chromium at [`WINDOW_WIDTH`] and reports what
/// it saw; writes a full-page screenshot to `screenshot`.
pub fn check_report(chromium: &Path, report: &Path, screenshot: &Path) -> Result<ReportCheck> {
    let html = std::fs::read_to_string(report).with_context(|| format!("{}: cannot read the report", report.display()))?;
    let dir = report.parent().unwrap_or(Path::new("."));
    let dir = dir.canonicalize().with_context(|| format!("{}", dir.display()))?;
    // The probe goes into a copy beside the report, so that relative paths resolve the same.
    let probe = dir.join(format!(".report-check-{}.html", std::process::id()));
    let probed = match html.find("<meta charset=utf-8>") {
        Some(at) => format!("{}{PROBE}{}", &html[..at + "<meta charset=utf-8>".len()], &html[at + "<meta charset=utf-8>".len()..]),
        None => format!("{PROBE}{html}"),
    };
    std::fs::write(&probe, probed).with_context(|| format!("{}: cannot write", probe.display()))?;
    let dumped = headless(chromium)
        .arg(format!("--window-size={WINDOW_WIDTH},900"))
        .args(["--virtual-time-budget=15000", "--dump-dom"])
        .arg(format!("file://{}", probe.display()))
        .output();
    let _ = std::fs::remove_file(&probe);
    let dumped = dumped.with_context(|| format!("cannot run {}", chromium.display()))?;
    let dom = String::from_utf8_lossy(&dumped.stdout);
    let Some(json) = dom.split("<pre id=\"vpdd-check\">").nth(1).and_then(|r| r.split("</pre>").next()) else {
        bail!(
            "{} opened {} but the page never finished loading (exit {}): {}",
            chromium.display(),
            report.display(),
            dumped.status,
            String::from_utf8_lossy(&dumped.stderr).lines().rev().take(3).collect::<Vec<_>>().join(" | ")
        );
    };
    let json = json.replace("&lt;", "<").replace("&gt;", ">").replace("&amp;", "&");
    let mut check: ReportCheck = serde_json::from_str(&json).with_context(|| format!("the page's findings: {json}"))?;
    check.missing_files = sources(&html).into_iter().filter(|s| !s.contains("://") && !dir.join(s).is_file()).collect();
    let height = check.height.clamp(900, 20_000);
    let shot = headless(chromium)
        .arg(format!("--window-size={WINDOW_WIDTH},{height}"))
        .arg(format!("--screenshot={}", screenshot.display()))
        .arg(format!("file://{}", dir.join(report.file_name().expect("a file")).display()))
        .output()
        .with_context(|| format!("cannot run {}", chromium.display()))?;
    if !screenshot.is_file() {
        bail!("{} wrote no screenshot of {}: {}", chromium.display(), report.display(), String::from_utf8_lossy(&shot.stderr).trim());
    }
    Ok(check)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn chromium() -> PathBuf {
        find_chromium().expect("no Chromium: scripts/setup.sh installs Debian's chromium package")
    }

    /// A page with one of each problem is caught on each count, and a clean
    /// one passes: the check can fail.
    #[test]
    fn the_browser_check_finds_each_kind_of_problem() {
        let dir = std::env::temp_dir().join(format!("vpdd-browser-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let png = dir.join("ok.png");
        vpdd_data::visual::save_png(&image::RgbImage::from_pixel(40, 30, image::Rgb([200, 0, 0])), &png).unwrap();
        std::fs::write(dir.join("bad.png"), b"not a png").unwrap();
        let head = "<!doctype html><meta charset=utf-8><title>t</title>";
        let bad = dir.join("bad.html");
        std::fs::write(
            &bad,
            format!(
                "{head}<img src=\"ok.png\"><img src=\"gone.png\"><img src=\"bad.png\"><video src=\"gone.mp4\"></video>\
                 <div style=\"width:3000px\">wide</div><script>console.error('boom'); undefinedFunction();</script>"
            ),
        )
        .unwrap();
        let c = check_report(&chromium(), &bad, &dir.join("bad-shot.png")).unwrap();
        assert_eq!(c.images, 3, "{c:?}");
        assert!(c.broken_images.contains(&"gone.png".to_string()) && c.broken_images.contains(&"bad.png".to_string()), "{c:?}");
        assert!(!c.broken_images.contains(&"ok.png".to_string()), "{c:?}");
        assert_eq!(c.missing_files, vec!["gone.png".to_string(), "gone.mp4".to_string()], "{c:?}");
        assert_eq!(c.broken_videos, vec!["gone.mp4".to_string()], "{c:?}");
        assert!(c.too_wide.iter().any(|e| e == "div"), "{c:?}");
        let errors = c.errors.join(" | ");
        assert!(errors.contains("boom") && errors.contains("undefinedFunction") && errors.contains("gone.png"), "{errors}");
        assert_eq!(c.problems().len(), 5, "{:?}", c.problems());
        assert!(dir.join("bad-shot.png").is_file());

        let good = dir.join("good.html");
        std::fs::write(&good, format!("{head}<p>fine</p><img src=\"ok.png\">")).unwrap();
        let c = check_report(&chromium(), &good, &dir.join("good-shot.png")).unwrap();
        assert!(c.problems().is_empty(), "{:?}", c.problems());
        assert_eq!(c.images, 1);
        let shot = image::open(dir.join("good-shot.png")).unwrap();
        assert_eq!(shot.width(), WINDOW_WIDTH);
        std::fs::remove_dir_all(dir).unwrap();
    }
}
