//! `cannula kin fk|ik|check`: forward and inverse kinematics as JSON lines (one output line per
//! input line, stdin to stdout) and the design check as a table or JSON.
//!
//! A bad line gives `{"error": "..."}` on its output line and the next lines are still processed.
//! `ik` starts each line from the line's `initial` joints, else warm from the previous line's
//! result (a trajectory streams through it as through the control loop); the first line, and
//! any line the local solve cannot reach, goes to a cold solve from a table of seeds.

use std::io::{BufRead, BufWriter, Write};
use std::path::PathBuf;

use anyhow::Context;
use serde::{Deserialize, Serialize};

use crate::config::Config;
use crate::kinematics::forward::roll_of;
use crate::kinematics::{
    BackbonePoint, DesignCheck, ForwardSolution, IkOptions, IkResult, IkTarget, Joints, Model,
    SeedTable,
};

#[derive(Debug, clap::Args)]
pub struct KinArgs {
    #[command(subcommand)]
    pub command: KinCommand,
}

#[derive(Debug, clap::Subcommand)]
pub enum KinCommand {
    /// Forward kinematics: joints in, tip pose, shape, energy, strain and stability out.
    Fk(ConfigArg),
    /// Inverse kinematics: tip targets in, feasible joints out.
    Ik(ConfigArg),
    /// The design check of Section III (eqs. 2-3, worst case over all rotations).
    Check {
        #[command(flatten)]
        config: ConfigArg,
        /// Machine-readable output.
        #[arg(long)]
        json: bool,
    },
}

#[derive(Debug, clap::Args)]
pub struct ConfigArg {
    /// Robot description (TOML).
    #[arg(long, default_value = "config/default.toml")]
    pub config: PathBuf,
}

/// Entry point of `cannula kin`.
pub fn run(args: KinArgs) -> anyhow::Result<()> {
    let path = match &args.command {
        KinCommand::Fk(c) | KinCommand::Ik(c) => &c.config,
        KinCommand::Check { config, .. } => &config.config,
    };
    let (config, warnings) =
        Config::load(path).with_context(|| format!("loading {}", path.display()))?;
    for w in &warnings {
        tracing::warn!("{}: {w}", path.display());
    }
    let model = Model::from_config(&config)?;
    let stdin = std::io::stdin().lock();
    let mut out = BufWriter::new(std::io::stdout().lock());
    match args.command {
        KinCommand::Fk(_) => run_fk(&model, stdin, &mut out)?,
        KinCommand::Ik(_) => run_ik(&model, stdin, &mut out)?,
        KinCommand::Check { json, .. } => {
            let check = model.design_check();
            if json {
                serde_json::to_writer(&mut out, &check)?;
                writeln!(out)?;
            } else {
                write_check_table(&check, &mut out)?;
            }
            out.flush()?;
            if !check.ok {
                let failed: Vec<&str> = check
                    .tubes
                    .iter()
                    .filter(|t| !t.ok)
                    .map(|t| t.name.as_str())
                    .collect();
                anyhow::bail!("design check failed for {}", failed.join(", "));
            }
        }
    }
    out.flush()?;
    Ok(())
}

/// One `fk` input line.
#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct FkRequest {
    pub beta_mm: Vec<f64>,
    pub alpha_rad: Vec<f64>,
    #[serde(default)]
    pub theta_init_rad: Option<Vec<f64>>,
    #[serde(default)]
    pub backbone_step_mm: Option<f64>,
}

#[derive(Debug, Serialize)]
struct TipOut {
    position_mm: [f64; 3],
    quaternion_wxyz: [f64; 4],
    direction: [f64; 3],
    roll_rad: f64,
}

#[derive(Debug, Serialize)]
struct RegionOut {
    start_mm: f64,
    length_mm: f64,
    curvature_per_mm: [f64; 2],
    tubes: Vec<usize>,
}

#[derive(Debug, Serialize)]
struct FkOut {
    tip: TipOut,
    tube_angles_rad: Vec<f64>,
    regions: Vec<RegionOut>,
    energy: f64,
    stability_margin: f64,
    stable: bool,
    max_strain: Vec<f64>,
    strain_ok: bool,
    #[serde(skip_serializing_if = "Option::is_none")]
    backbone_mm: Option<Vec<[f64; 3]>>,
}

fn tip_out(sol: &ForwardSolution) -> TipOut {
    let p = sol.position();
    let q = sol.tip.rotation.quaternion();
    let d = sol.direction();
    TipOut {
        position_mm: [p.x, p.y, p.z],
        quaternion_wxyz: [q.w, q.i, q.j, q.k],
        direction: [d.x, d.y, d.z],
        roll_rad: roll_of(&sol.tip.rotation),
    }
}

fn error_line(e: anyhow::Error) -> String {
    serde_json::json!({ "error": format!("{e:#}") }).to_string()
}

/// The JSON of an output line, or an error when any number in it is not finite (JSON would
/// print `null`, which a reader could take for a missing value next to `"stable": true`).
fn finite_line(out: &impl Serialize) -> anyhow::Result<String> {
    let value = serde_json::to_value(out)?;
    if let Some(path) = first_null(&value, String::new()) {
        anyhow::bail!(
            "the model gives a non-finite {path} here: the input is outside what it can evaluate"
        );
    }
    Ok(serde_json::to_string(&value)?)
}

/// Where the first `null` is (output structs skip their absent options, so a `null` is a
/// NaN or an infinity).
fn first_null(value: &serde_json::Value, path: String) -> Option<String> {
    use serde_json::Value;
    match value {
        Value::Null => Some(path),
        Value::Array(items) => items
            .iter()
            .enumerate()
            .find_map(|(i, v)| first_null(v, format!("{path}[{i}]"))),
        Value::Object(map) => map.iter().find_map(|(k, v)| {
            let p = if path.is_empty() {
                k.clone()
            } else {
                format!("{path}.{k}")
            };
            first_null(v, p)
        }),
        _ => None,
    }
}

/// Calls `answer` for every non-empty line and writes its output line. A line that is not
/// UTF-8 gets an error line of its own; the stream goes on.
fn each_line(
    mut input: impl BufRead,
    out: &mut impl Write,
    mut answer: impl FnMut(&str) -> String,
) -> std::io::Result<()> {
    let mut bytes = Vec::new();
    let mut number = 0usize;
    loop {
        bytes.clear();
        if input.read_until(b'\n', &mut bytes)? == 0 {
            return Ok(());
        }
        number += 1;
        let line = match std::str::from_utf8(&bytes) {
            Ok(text) => answer_or_skip(text, &mut answer),
            Err(e) => Some(error_line(anyhow::anyhow!(
                "input line {number} is not valid UTF-8 (invalid byte at offset {})",
                e.valid_up_to()
            ))),
        };
        if let Some(line) = line {
            writeln!(out, "{line}")?;
        }
    }
}

fn answer_or_skip(text: &str, answer: &mut impl FnMut(&str) -> String) -> Option<String> {
    let text = text.trim_end_matches(['\n', '\r']);
    (!text.trim().is_empty()).then(|| answer(text))
}

/// The output line for one `fk` input line.
pub fn fk_line(model: &Model, line: &str) -> String {
    match fk_value(model, line) {
        Ok(s) => s,
        Err(e) => error_line(e),
    }
}

fn fk_value(model: &Model, line: &str) -> anyhow::Result<String> {
    let req: FkRequest = serde_json::from_str(line).context("bad input line")?;
    let q = Joints::new(&req.beta_mm, &req.alpha_rad)?;
    if let Some(theta) = &req.theta_init_rad {
        if let Some((i, v)) = theta.iter().enumerate().find(|(_, v)| {
            !(v.is_finite() && v.abs() <= crate::kinematics::joints::MAX_JOINT_VALUE)
        }) {
            anyhow::bail!("theta_init_rad[{i}] = {v} is outside [-10000, 10000] rad");
        }
    }
    let sol = model.forward(&q, req.theta_init_rad.as_deref())?;
    let backbone_mm = match req.backbone_step_mm {
        None => None,
        Some(step) => {
            let mut pts: Vec<BackbonePoint> = Vec::new();
            model.backbone(&sol, step, &mut pts)?;
            Some(pts.iter().map(|p| p.position_mm).collect())
        }
    };
    let out = FkOut {
        tip: tip_out(&sol),
        tube_angles_rad: sol.theta().to_vec(),
        regions: sol
            .regions()
            .iter()
            .map(|r| RegionOut {
                start_mm: r.start_mm,
                length_mm: r.length_mm,
                curvature_per_mm: r.curvature_per_mm,
                tubes: r.tube_indices().collect(),
            })
            .collect(),
        energy: sol.energy(),
        stability_margin: sol.stability_margin,
        stable: sol.stable,
        max_strain: sol.max_strain().to_vec(),
        strain_ok: sol.strain_ok,
        backbone_mm,
    };
    finite_line(&out)
}

/// Runs `fk` over every line of `input`.
pub fn run_fk(model: &Model, input: impl BufRead, out: &mut impl Write) -> std::io::Result<()> {
    each_line(input, out, |line| fk_line(model, line))
}

/// One `ik` input line.
#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct IkRequest {
    pub position_mm: [f64; 3],
    #[serde(default)]
    pub direction: Option<[f64; 3]>,
    #[serde(default)]
    pub roll_rad: Option<f64>,
    #[serde(default)]
    pub initial: Option<InitialJoints>,
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct InitialJoints {
    pub beta_mm: Vec<f64>,
    pub alpha_rad: Vec<f64>,
}

#[derive(Debug, Serialize)]
struct IkOut<'a> {
    beta_mm: &'a [f64],
    alpha_rad: &'a [f64],
    converged: bool,
    reachable: bool,
    position_error_mm: f64,
    direction_error_rad: f64,
    roll_error_rad: f64,
    iterations: u32,
    tip: TipOut,
}

/// State carried between `ik` lines: the last result warm-starts the next line.
pub struct IkSession<'m> {
    model: &'m Model,
    last: Option<IkResult>,
    seeds: Option<SeedTable>,
}

/// Seeds of cold solves (about 40 ms to build, once, on the first cold line).
const SEED_SAMPLES: usize = 4096;

impl<'m> IkSession<'m> {
    pub fn new(model: &'m Model) -> Self {
        IkSession {
            model,
            last: None,
            seeds: None,
        }
    }

    fn cold(&mut self, target: &IkTarget, options: &IkOptions) -> anyhow::Result<IkResult> {
        let model = self.model;
        let seeds = self
            .seeds
            .get_or_insert_with(|| model.seed_table(SEED_SAMPLES));
        Ok(model.inverse_cold(target, seeds, options)?)
    }

    /// The output line for one `ik` input line.
    pub fn line(&mut self, line: &str) -> String {
        match self.solve(line) {
            Ok(s) => s,
            Err(e) => error_line(e),
        }
    }

    fn solve(&mut self, line: &str) -> anyhow::Result<String> {
        let req: IkRequest = serde_json::from_str(line).context("bad input line")?;
        let target = IkTarget::new(req.position_mm, req.direction, req.roll_rad)?;
        let model = self.model;
        let options = IkOptions::default();
        let result = match (&req.initial, self.last) {
            (Some(init), _) => {
                let q = Joints::new(&init.beta_mm, &init.alpha_rad)?;
                model.check_joints(&q)?;
                let r = model.inverse(&target, &q, None, &options)?;
                if r.reachable {
                    r
                } else {
                    better(r, self.cold(&target, &options)?)
                }
            }
            (None, Some(last)) => {
                let r =
                    model.inverse(&target, &last.joints, Some(last.solution.theta()), &options)?;
                if r.reachable {
                    r
                } else {
                    better(r, self.cold(&target, &options)?)
                }
            }
            (None, None) => self.cold(&target, &options)?,
        };
        let out = IkOut {
            beta_mm: result.joints.beta(),
            alpha_rad: result.joints.alpha(),
            converged: result.converged,
            reachable: result.reachable,
            position_error_mm: result.position_error_mm,
            direction_error_rad: result.direction_error_rad,
            roll_error_rad: result.roll_error_rad,
            iterations: result.iterations,
            tip: tip_out(&result.solution),
        };
        let line = finite_line(&out)?;
        // Only a finite answer warm-starts the next line.
        self.last = Some(result);
        Ok(line)
    }
}

/// The reachable one, else the one with the smaller position error.
fn better(a: IkResult, b: IkResult) -> IkResult {
    if b.reachable && !a.reachable
        || (a.reachable == b.reachable && b.position_error_mm < a.position_error_mm)
    {
        b
    } else {
        a
    }
}

/// Runs `ik` over every line of `input`.
pub fn run_ik(model: &Model, input: impl BufRead, out: &mut impl Write) -> std::io::Result<()> {
    let mut session = IkSession::new(model);
    each_line(input, out, |line| session.line(line))
}

/// The design check as a table for people.
pub fn write_check_table(check: &DesignCheck, out: &mut impl Write) -> std::io::Result<()> {
    writeln!(
        out,
        "{:<10} {:>10} {:>10} {:>10} {:>10} {:>11} {:>10} {:>8} {:>7}  result",
        "tube",
        "kappa",
        "eq2 bound",
        "eq3 bound",
        "margin",
        "dkappa max",
        "margin",
        "strain",
        "limit"
    )?;
    for t in &check.tubes {
        writeln!(
            out,
            "{:<10} {:>10.5} {:>10.5} {:>10.5} {:>10.5} {:>11.5} {:>10.5} {:>8.4} {:>7.4}  {}",
            t.name,
            t.precurvature_per_mm,
            t.bending_bound_per_mm,
            t.straightening_bound_per_mm,
            t.precurvature_margin_per_mm,
            t.delta_kappa_max_per_mm,
            t.delta_kappa_margin_per_mm,
            t.worst_strain,
            t.strain_limit,
            if t.ok { "ok" } else { "FAIL" }
        )?;
    }
    for p in &check.pairs {
        writeln!(
            out,
            "stability {:<10} / {:<10} overlap {:>6.1} mm  GJ_eff {:>9.3} vs bending {:>9.3} N mm/rad  ratio {:>6.3}  {}",
            check.tubes[p.inner].name,
            check.tubes[p.outer].name,
            p.overlap_mm,
            p.torsional_stiffness,
            p.bending_coupling,
            p.ratio,
            if p.snap_free { "snap-free" } else { "may snap near 180 deg (warning)" }
        )?;
    }
    writeln!(
        out,
        "curvatures in 1/mm; eq. 3 margin of the pre-curvature and of Section III-C's worst case \
         (all other tubes at 180 degrees): {}",
        if check.ok { "all tubes ok" } else { "FAILED" }
    )?;
    Ok(())
}
