//! `--report FILE.html`: one self-contained page (inline CSS, plots as inline SVG, no scripts,
//! no external URLs) that opens in any browser from the file system.

use std::fmt::Write;

use super::summary::{level_name, Summary};
use super::{plot, Review, ReviewError};

/// Escapes text for HTML content and attribute values.
pub fn escape(s: &str) -> String {
    let mut out = String::with_capacity(s.len());
    for c in s.chars() {
        match c {
            '&' => out.push_str("&amp;"),
            '<' => out.push_str("&lt;"),
            '>' => out.push_str("&gt;"),
            '"' => out.push_str("&quot;"),
            '\'' => out.push_str("&#39;"),
            _ => out.push(c),
        }
    }
    out
}

fn num(v: Option<f64>, digits: usize) -> String {
    match v {
        Some(v) if v.is_finite() => format!("{v:.digits$}"),
        _ => "&ndash;".into(),
    }
}

const STYLE: &str = r#"
body { font-family: system-ui, -apple-system, "Segoe UI", sans-serif; margin: 0; color: #222; background: #f6f7f9; }
header { background: #1f3b57; color: white; padding: 16px 28px; }
header h1 { margin: 0 0 4px 0; font-size: 22px; }
header .sub { opacity: 0.85; font-size: 14px; }
main { padding: 12px 28px 40px 28px; max-width: 1280px; }
section { background: white; border-radius: 6px; padding: 12px 18px; margin: 14px 0; box-shadow: 0 1px 2px rgba(0,0,0,0.08); }
h2 { font-size: 17px; margin: 4px 0 10px 0; color: #1f3b57; }
table { border-collapse: collapse; font-size: 13px; }
th, td { padding: 3px 10px; border-bottom: 1px solid #e4e6ea; text-align: left; vertical-align: top; }
td.n { text-align: right; font-variant-numeric: tabular-nums; }
.grid { display: flex; flex-wrap: wrap; gap: 10px 40px; }
.kv td:first-child { color: #555; }
.bad { color: #b3261e; font-weight: 600; }
.ok { color: #1e7b34; }
.level-4, .level-5 { background: #fdecea; }
.level-3 { background: #fff6e0; }
.scroll { max-height: 420px; overflow-y: auto; }
figure { margin: 8px 0 18px 0; }
figure svg { max-width: 100%; height: auto; border: 1px solid #e4e6ea; }
figcaption { font-size: 13px; color: #555; margin-bottom: 4px; }
.timeline { display: flex; height: 22px; border: 1px solid #ccc; margin: 6px 0 10px 0; }
.timeline div { height: 100%; overflow: hidden; font-size: 11px; line-height: 22px; padding-left: 3px; color: #111; white-space: nowrap; }
"#;

/// Mode colours for the timeline bar.
fn mode_colour(mode: &str) -> &'static str {
    match mode {
        "fault" => "#f28b82",
        "hold" => "#cfd8dc",
        "move_tip" => "#a7c7e7",
        "move_joints" => "#b5e0b8",
        "jog" => "#ffe199",
        "homing" => "#d7b8f3",
        "disabled" | "idle" => "#eeeeee",
        _ => "#e0e0e0",
    }
}

/// The report page for a review.
pub fn report(r: &Review) -> Result<String, ReviewError> {
    let svgs = plot::all_svgs(&r.plots)?;
    Ok(page(&r.summary, &svgs))
}

/// The page from a summary and already drawn plots.
pub fn page(s: &Summary, svgs: &[(&'static str, String)]) -> String {
    let mut h = String::with_capacity(64 * 1024 + svgs.iter().map(|s| s.1.len()).sum::<usize>());
    let t = &s.timing;
    let title = std::path::Path::new(&s.file.path)
        .file_name()
        .map(|f| f.to_string_lossy().into_owned())
        .unwrap_or_else(|| s.file.path.clone());
    let _ = write!(
        h,
        "<!DOCTYPE html>\n<html lang=\"en\"><head><meta charset=\"utf-8\">\
         <meta name=\"viewport\" content=\"width=device-width, initial-scale=1\">\
         <title>Run review: {}</title><style>{STYLE}</style></head><body>",
        escape(&title)
    );
    let file_state = if s.file.finished {
        "<span class=\"ok\">finished cleanly</span>".to_string()
    } else if s.file.complete {
        "data complete, no footer".to_string()
    } else {
        "<span class=\"bad\">cut short (crash): reviewed up to the last complete chunk</span>"
            .to_string()
    };
    let _ = write!(
        h,
        "<header><h1>Run review: {}</h1><div class=\"sub\">started {} &middot; {:.3} s &middot; \
         {} cycles &middot; {}</div></header><main>",
        escape(&title),
        escape(&s.window.origin_utc),
        t.duration_s,
        t.cycles,
        file_state
    );

    // Overview.
    h.push_str(
        "<section id=\"overview\"><h2>Overview</h2><div class=\"grid\"><table class=\"kv\">",
    );
    let mut kv = |k: &str, v: String| {
        let _ = write!(h, "<tr><td>{}</td><td>{}</td></tr>", escape(k), v);
    };
    kv("file", escape(&s.file.path));
    kv(
        "size",
        format!("{} bytes, {} messages", s.file.bytes, s.file.messages),
    );
    if let Some(v) = s.file.metadata.get("version") {
        kv("recorded by", format!("cannula {}", escape(v)));
    }
    if s.window.from.is_some() || s.window.to.is_some() {
        kv(
            "window",
            format!(
                "{} .. {} s (from {}, to {})",
                num(s.window.from_s, 3),
                num(s.window.to_s, 3),
                escape(s.window.from.as_deref().unwrap_or("start")),
                escape(s.window.to.as_deref().unwrap_or("end"))
            ),
        );
    }
    kv("duration", format!("{:.3} s", t.duration_s));
    kv(
        "cycles",
        format!(
            "{} (#{} .. #{})",
            t.cycles,
            t.first_cycle.map_or("-".into(), |c| c.to_string()),
            t.last_cycle.map_or("-".into(), |c| c.to_string())
        ),
    );
    kv(
        "rate",
        format!(
            "achieved {} Hz of nominal {} Hz",
            num(t.achieved_rate_hz, 2),
            num(t.nominal_rate_hz, 2)
        ),
    );
    let l = &t.lateness_us;
    kv(
        "wake-up lateness",
        format!(
            "p50 {:.1} us, p99 {:.1} us, p99.9 {:.1} us, max {:.1} us",
            l.p50, l.p99, l.p99_9, l.max
        ),
    );
    let stall_class = if t.stalls > 0 { "bad" } else { "ok" };
    let lost_class = if t.lost_records + t.unattributed > 0 {
        "bad"
    } else {
        "ok"
    };
    kv(
        "overruns",
        format!(
            "<span class=\"{stall_class}\">{} cycles skipped by the loop in {} stalls</span>; \
             <span class=\"{lost_class}\">{} records lost from the recording in {} gaps{}</span>; \
             {} cycles more than a period late",
            t.skipped_cycles,
            t.stalls,
            t.lost_records,
            t.recording_gaps,
            if t.unattributed > 0 {
                format!(", {} missing cycles of unknown cause", t.unattributed)
            } else {
                String::new()
            },
            t.late_by_more_than_a_period
        ),
    );
    h.push_str("</table><table class=\"kv\">");
    let mut kv = |k: &str, v: String| {
        let _ = write!(h, "<tr><td>{}</td><td>{}</td></tr>", escape(k), v);
    };
    let ik = &s.ik;
    kv(
        "inverse kinematics",
        format!(
            "ran in {} cycles, iterations mean {:.2}, p99 {}, max {}",
            ik.cycles_run, ik.iterations_mean, ik.iterations_p99, ik.iterations_max
        ),
    );
    let ik_class = if ik.failures > 0 { "bad" } else { "ok" };
    kv(
        "IK failures",
        format!(
            "<span class=\"{ik_class}\">{}</span> (residual &gt; {} or none){}",
            ik.failures,
            ik.failure_residual,
            ik.first_failure_s
                .map(|f| format!(", first at {f:.3} s"))
                .unwrap_or_default()
        ),
    );
    let m = &s.margins;
    kv(
        "stability margin (min)",
        format!(
            "{}{}",
            num(m.stability_margin_min, 4),
            m.stability_margin_min_at_s
                .map(|t| format!(" at {t:.3} s"))
                .unwrap_or_default()
        ),
    );
    kv(
        "peak strain",
        format!(
            "{}{} (limit {}, margin {})",
            num(m.max_strain_peak, 5),
            m.max_strain_peak_at_s
                .map(|t| format!(" at {t:.3} s"))
                .unwrap_or_default(),
            num(m.strain_limit, 4),
            num(m.strain_margin_min, 5)
        ),
    );
    let hl = &s.health;
    let health_class = if hl.sequence_gaps() + hl.dropped() > 0 || !s.file.complete {
        "bad"
    } else {
        "ok"
    };
    kv(
        "recording health",
        format!(
            "<span class=\"{health_class}\">{} sequence numbers missing, {} records dropped</span>",
            hl.sequence_gaps(),
            hl.dropped()
        ),
    );
    kv(
        "faults / marks / commands",
        format!(
            "{} / {} / {}",
            s.faults().count(),
            s.marks().count(),
            s.commands.len()
        ),
    );
    h.push_str("</table></div></section>");

    // Tracking.
    h.push_str(
        "<section id=\"tracking\"><h2>Tracking error (commanded &minus; measured)</h2><table>\
         <tr><th>axis</th><th>RMS</th><th>max</th><th>max at</th><th>samples</th></tr>",
    );
    for a in &s.tracking {
        let _ = write!(
            h,
            "<tr><td>{}</td><td class=\"n\">{:.4} {}</td><td class=\"n\">{:.4} {}</td>\
             <td class=\"n\">{} s</td><td class=\"n\">{}</td></tr>",
            escape(&a.axis),
            a.rms,
            a.unit,
            a.max,
            a.unit,
            num(a.max_at_s, 3),
            a.samples
        );
    }
    let tip = &s.tip;
    let _ = write!(
        h,
        "<tr><td>tip position</td><td class=\"n\">{:.4} mm</td><td class=\"n\">{:.4} mm</td>\
         <td class=\"n\">{} s</td><td class=\"n\">{}</td></tr>\
         <tr><td>tip orientation</td><td class=\"n\">{:.4} deg</td><td class=\"n\">{:.4} deg</td>\
         <td></td><td class=\"n\">{}</td></tr></table>",
        tip.position_rms_mm,
        tip.position_max_mm,
        num(tip.position_max_at_s, 3),
        tip.samples,
        tip.orientation_rms_deg,
        tip.orientation_max_deg,
        tip.samples
    );

    h.push_str(
        "<h2>Per mode</h2><table><tr><th>mode</th><th>cycles</th><th>time</th>\
         <th>tip RMS</th><th>tip max</th><th>translation RMS</th><th>rotation RMS</th></tr>",
    );
    for m in &s.by_mode {
        let _ = write!(
            h,
            "<tr><td>{}</td><td class=\"n\">{}</td><td class=\"n\">{:.3} s</td>\
             <td class=\"n\">{:.4} mm</td><td class=\"n\">{:.4} mm</td>\
             <td class=\"n\">{:.4} mm</td><td class=\"n\">{:.4} deg</td></tr>",
            escape(&m.mode),
            m.cycles,
            m.seconds,
            m.tip_position_rms_mm,
            m.tip_position_max_mm,
            m.translation_rms_mm,
            m.rotation_rms_deg
        );
    }
    h.push_str("</table></section>");

    // Modes.
    h.push_str("<section id=\"modes\"><h2>Modes</h2>");
    let span = s.modes.last().map(|l| l.to_s).unwrap_or(0.0).max(1e-9)
        - s.modes.first().map(|f| f.from_s).unwrap_or(0.0);
    if !s.modes.is_empty() && span > 0.0 {
        h.push_str("<div class=\"timeline\">");
        for (i, seg) in s.modes.iter().enumerate() {
            let end = s.modes.get(i + 1).map_or(seg.to_s, |n| n.from_s);
            let w = ((end - seg.from_s) / span * 100.0).max(0.2);
            let _ = write!(
                h,
                "<div style=\"width:{w:.3}%;background:{}\" title=\"{} {:.3}..{:.3} s\">{}</div>",
                mode_colour(&seg.mode),
                escape(&seg.mode),
                seg.from_s,
                end,
                escape(&seg.mode)
            );
        }
        h.push_str("</div>");
    }
    h.push_str("<div class=\"scroll\"><table><tr><th>from</th><th>to</th><th>mode</th><th>cycles</th><th>first cycle</th></tr>");
    for seg in &s.modes {
        let _ = write!(
            h,
            "<tr><td class=\"n\">{:.3} s</td><td class=\"n\">{:.3} s</td><td>{}</td>\
             <td class=\"n\">{}</td><td class=\"n\">{}</td></tr>",
            seg.from_s,
            seg.to_s,
            escape(&seg.mode),
            seg.cycles,
            seg.first_cycle
        );
    }
    h.push_str("</table></div></section>");

    // Plots.
    h.push_str("<section id=\"plots\"><h2>Plots</h2>");
    for (name, svg) in svgs {
        let caption = match *name {
            "joints" => "Joints, commanded (blue) against measured (orange); red lines are faults.",
            "tip_error" => "Tip position error over time.",
            "lateness" => "Wake-up lateness of the control loop (log scale).",
            "backbone" => "Backbone shape at chosen times, in two projections.",
            _ => "",
        };
        // Inline SVG in HTML needs no namespace declaration; dropping it leaves the page with
        // no URL at all.
        let svg = svg.replacen(" xmlns=\"http://www.w3.org/2000/svg\"", "", 1);
        let _ = write!(
            h,
            "<figure id=\"plot-{name}\" class=\"plot\"><figcaption>{caption}</figcaption>{svg}</figure>"
        );
    }
    h.push_str("</section>");

    // Events.
    let _ = write!(
        h,
        "<section id=\"events\"><h2>Events ({})</h2><div class=\"scroll\"><table>\
         <tr><th>time</th><th>level</th><th>source</th><th>message</th></tr>",
        s.events.len()
    );
    for e in &s.events {
        let _ = write!(
            h,
            "<tr class=\"level-{}\"><td class=\"n\">{:.3} s</td><td>{}</td><td>{}</td><td>{}</td></tr>",
            e.level,
            e.t_s,
            level_name(e.level),
            escape(&e.name),
            escape(&e.message)
        );
    }
    h.push_str("</table></div></section>");

    // Commands.
    let _ = write!(
        h,
        "<section id=\"commands\"><h2>Operator commands ({})</h2><div class=\"scroll\"><table>\
         <tr><th>time</th><th>command</th><th>outcome</th><th>request</th></tr>",
        s.commands.len()
    );
    for c in &s.commands {
        let outcome = match (c.ok, &c.error) {
            (_, Some(e)) => format!("<span class=\"bad\">{}</span>", escape(e)),
            (Some(true), None) => "<span class=\"ok\">ok</span>".into(),
            (Some(false), None) => "<span class=\"bad\">refused</span>".into(),
            (None, None) => "&ndash;".into(),
        };
        let _ = write!(
            h,
            "<tr><td class=\"n\">{:.3} s</td><td>{}</td><td>{outcome}</td><td><code>{}</code></td></tr>",
            c.t_s,
            escape(&c.cmd),
            escape(&c.request.to_string())
        );
    }
    h.push_str("</table></div></section>");

    // Health.
    h.push_str("<section id=\"health\"><h2>Recording health</h2><table><tr><th>topic</th><th>messages</th><th>missing sequence numbers</th><th>out of order</th></tr>");
    for tp in &hl.topics {
        let _ = write!(
            h,
            "<tr><td>{}</td><td class=\"n\">{}</td><td class=\"n\">{}</td><td class=\"n\">{}</td></tr>",
            escape(&tp.topic),
            tp.messages,
            tp.sequence_gaps,
            tp.out_of_order
        );
    }
    h.push_str("</table>");
    if let Some(r) = &hl.recorder {
        let _ = write!(
            h,
            "<p>Recorder counters: {} state records, {} CAN frames, {} loop events and {} operator \
             messages dropped; {} drop warnings in the log.</p>",
            r.state_dropped, r.can_dropped, r.event_dropped, r.async_dropped, hl.drop_warnings
        );
    }
    if let Some(e) = &s.file.stopped_by {
        let _ = write!(
            h,
            "<p class=\"bad\">Reading stopped at the cut: {}</p>",
            escape(e)
        );
    }
    let _ = writeln!(
        h,
        "<p>CAN frames in the window: {} received, {} sent.</p></section></main></body></html>",
        hl.can_rx, hl.can_tx
    );
    h
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn escape_handles_markup() {
        assert_eq!(
            escape("<a href=\"x\">&'"),
            "&lt;a href=&quot;x&quot;&gt;&amp;&#39;"
        );
    }
}
