//! `cannula calibrate`: fits the kinematic model to measured tip positions and prints the errors
//! before and after, each parameter with its standard uncertainty, the held-out error and the
//! parameters the data cannot identify; `--out` writes the calibrated configuration.

use std::io::Write;
use std::path::PathBuf;

use anyhow::Context;

use crate::calibration::{
    self, calibrate, parse_fit_list, CalibrationOptions, CalibrationReport, Frame, DEFAULT_FIT,
};
use crate::config::Config;
use crate::kinematics::Model;

#[derive(Debug, clap::Args)]
pub struct CalibrateArgs {
    /// Robot description (TOML) whose model is fitted.
    #[arg(long, default_value = "config/default.toml")]
    pub config: PathBuf,
    /// Measurements (CSV): beta{i}_mm, alpha{i}_rad, x_mm, y_mm, z_mm, optionally dir_x, dir_y,
    /// dir_z and path_start; `# frame: base` in a comment line when the positions are already in
    /// the robot's base frame (else the tracker pose is fitted too).
    #[arg(long)]
    pub measurements: PathBuf,
    /// Parameters to fit: curvature, stiffness, poisson, extension_offset, rotation_offset, each
    /// optionally `:TUBE` (name or number, 1 = innermost).
    #[arg(long, default_value = DEFAULT_FIT)]
    pub fit: String,
    /// Folds of the cross-validation for the held-out error (0: none).
    #[arg(long, default_value_t = 5)]
    pub folds: usize,
    /// Weight of the direction residuals (mm per unit of direction error), when rows have them.
    #[arg(long, default_value_t = 10.0)]
    pub direction_weight_mm: f64,
    /// Write the calibrated configuration here (comments and layout of --config kept).
    #[arg(long)]
    pub out: Option<PathBuf>,
    /// Machine-readable output (one JSON object).
    #[arg(long)]
    pub json: bool,
}

/// Entry point of `cannula calibrate`.
pub fn run(args: CalibrateArgs) -> anyhow::Result<()> {
    let (config, warnings) =
        Config::load(&args.config).with_context(|| format!("loading {}", args.config.display()))?;
    for w in &warnings {
        tracing::warn!("{}: {w}", args.config.display());
    }
    let original = std::fs::read_to_string(&args.config)
        .with_context(|| format!("reading {}", args.config.display()))?;
    let model = Model::from_config(&config)?;
    let text = std::fs::read_to_string(&args.measurements)
        .with_context(|| format!("reading {}", args.measurements.display()))?;
    let measurements = calibration::measurements::parse(&text, &model)
        .with_context(|| format!("in {}", args.measurements.display()))?;
    let names: Vec<String> = (0..model.tube_count())
        .map(|i| model.tube_name(i).to_owned())
        .collect();
    let fit = parse_fit_list(&args.fit, &names, measurements.frame == Frame::Tracker)
        .map_err(anyhow::Error::msg)?;
    if args.out.is_some() {
        // Refuse before the fit, not after, when a fitted value has no place in the file.
        calibration::write::check_targets(&original, &fit)
            .with_context(|| format!("--out from {}", args.config.display()))?;
    }
    let options = CalibrationOptions {
        fit,
        folds: args.folds,
        direction_weight_mm: args.direction_weight_mm,
    };
    let report = calibrate(&config, &measurements, &options)?;
    let mut out = std::io::stdout().lock();
    if args.json {
        serde_json::to_writer(&mut out, &report)?;
        writeln!(out)?;
    } else {
        print_report(&report, &args, &mut out)?;
    }
    if let Some(path) = &args.out {
        let text = calibration::write::calibrated_config(
            &original,
            &report,
            &args.measurements.display().to_string(),
            std::time::SystemTime::now(),
        )?;
        std::fs::write(path, text).with_context(|| format!("writing {}", path.display()))?;
        if !args.json {
            writeln!(
                out,
                "wrote the calibrated configuration to {}",
                path.display()
            )?;
        }
    }
    Ok(())
}

fn print_report(
    r: &CalibrationReport,
    args: &CalibrateArgs,
    out: &mut impl Write,
) -> std::io::Result<()> {
    writeln!(
        out,
        "calibration of {} from {}: {} rows ({} residuals), positions in the {} frame, robot \
         length {:.1} mm; {} iterations{}",
        args.config.display(),
        args.measurements.display(),
        r.rows,
        r.residuals,
        match r.frame {
            Frame::Tracker => "tracker's",
            Frame::Base => "base",
        },
        r.robot_length_mm,
        r.iterations,
        if r.converged { "" } else { " (not converged)" }
    )?;
    writeln!(out)?;
    writeln!(
        out,
        "{:<26}{:>10}{:>10}{:>8}{:>10}{:>10}",
        "tip error", "RMS mm", "max mm", "line", "RMS %", "max %"
    )?;
    let mut line = |label: &str, e: &calibration::TipErrors| {
        writeln!(
            out,
            "{:<26}{:>10.3}{:>10.3}{:>8}{:>10.3}{:>10.3}",
            label, e.rms_mm, e.max_mm, e.max_line, e.rms_percent_of_length, e.max_percent_of_length
        )
    };
    line("before (nominal model)", &r.before)?;
    line("after (calibrated)", &r.after)?;
    if let Some(h) = &r.held_out {
        line(&format!("held out ({}-fold)", h.folds), &h.errors)?;
    }
    writeln!(out)?;
    writeln!(
        out,
        "{:<36}{:>14}{:>14}{:>14}  {:<6}",
        "parameter", "nominal", "fitted", "std. unc.", "unit"
    )?;
    for p in &r.parameters {
        let u = p
            .uncertainty
            .map(|u| format!("{u:.3e}"))
            .unwrap_or_else(|| "none".into());
        let nominal = p
            .nominal
            .map(|v| format!("{v:.6}"))
            .unwrap_or_else(|| "-".into());
        writeln!(
            out,
            "{:<36}{:>14}{:>14.6}{:>14}  {:<6}{}",
            p.name,
            nominal,
            p.value,
            u,
            p.unit,
            if p.identifiable {
                ""
            } else {
                "  NOT IDENTIFIED"
            }
        )?;
    }
    if !r.warnings.is_empty() {
        writeln!(out)?;
        writeln!(out, "warnings:")?;
        for w in &r.warnings {
            writeln!(out, "  {w}")?;
        }
    }
    Ok(())
}
