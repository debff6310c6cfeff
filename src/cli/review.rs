//! `cannula review RUN.mcap`: what happened in a run, for people (default) or machines
//! (`--json`), with optional plots, an HTML report and CSV export.

use std::path::PathBuf;

use anyhow::Context;

use crate::review::{self, Bound, ReviewOptions};

#[derive(Debug, clap::Args)]
pub struct ReviewArgs {
    /// The recording: `runs/NAME.mcap`, or `NAME.mcap.partial` left by a crash.
    pub input: PathBuf,
    /// Print the summary as JSON instead of text.
    #[arg(long)]
    pub json: bool,
    /// Write SVG plots into this directory.
    #[arg(long, value_name = "DIR")]
    pub plot: Option<PathBuf>,
    /// Write a self-contained HTML report (summary and plots inline).
    #[arg(long, value_name = "FILE.html")]
    pub report: Option<PathBuf>,
    /// Write one CSV file per topic into this directory.
    #[arg(long, value_name = "DIR")]
    pub csv: Option<PathBuf>,
    /// Start of the window: seconds from the first cycle, or the text of a mark.
    #[arg(long, value_name = "SECONDS|MARK")]
    pub from: Option<String>,
    /// End of the window: seconds from the first cycle, or the text of a mark.
    #[arg(long, value_name = "SECONDS|MARK")]
    pub to: Option<String>,
    /// Times (seconds from the first cycle) of the backbone shapes to draw, comma separated
    /// (default: five spread over the window).
    #[arg(long, value_name = "S,S,...", value_delimiter = ',')]
    pub shapes_at: Vec<f64>,
    /// IK residual above which a cycle counts as an IK failure.
    #[arg(long, default_value_t = review::DEFAULT_IK_FAILURE_RESIDUAL)]
    pub ik_failure_residual: f64,
}

pub fn run(args: ReviewArgs) -> anyhow::Result<()> {
    let options = ReviewOptions {
        from: args.from.as_deref().map(Bound::parse),
        to: args.to.as_deref().map(Bound::parse),
        ik_failure_residual: args.ik_failure_residual,
        plots: args.plot.is_some() || args.report.is_some(),
        shape_times_s: args.shapes_at,
        csv_dir: args.csv.clone(),
    };
    let r = review::review(&args.input, &options)?;
    if args.json {
        println!("{}", serde_json::to_string_pretty(&r.summary)?);
    } else {
        print!("{}", r.summary);
    }
    // File notes go to stderr so stdout stays the summary alone (pipe-friendly with --json).
    if let Some(dir) = &args.plot {
        for p in review::plot::write_all(&r.plots, dir)? {
            eprintln!("plot written: {}", p.display());
        }
    }
    if let Some(path) = &args.report {
        let page = review::html::report(&r)?;
        std::fs::write(path, page).with_context(|| format!("writing {}", path.display()))?;
        eprintln!("report written: {}", path.display());
    }
    for (p, rows) in &r.csv_files {
        eprintln!("csv written: {} ({rows} rows)", p.display());
    }
    Ok(())
}
