//! `cannula kin fk|ik|check`: forward and inverse kinematics as JSON lines (one output line per
//! input line, stdin to stdout) and the design check as a table or JSON.
//!
//! A bad line gives `{"error": "..."}` on its output line and the next lines are still processed.
//! `ik` answers hold along a path: from the line's `initial` joints (else the configured home
//! pose, `control.home_*`) along the straight joint-space line to the answer, which is what
//! `move_joints` drives. The reported tip, `converged` and `reachable` are those of the
//! equilibrium followed along that line; the search tries the start, then a table of seeds, and
//! keeps the closest path-consistent answer when none reaches the target. `fk` with `path_from`
//! (or `initial`) follows the equilibrium from those joints, through any snap (named); without
//! it, from the straight configuration. Both say `bistable` when the joints admit another
//! stable equilibrium, with that branch's tip.

use std::io::{BufRead, BufWriter, Write};
use std::path::PathBuf;

use anyhow::Context;
use serde::{Deserialize, Serialize};

use crate::config::Config;
use crate::kinematics::forward::roll_of;
use crate::kinematics::{
    BackbonePoint, BranchSurvey, DesignCheck, ForwardSolution, IkOptions, IkTarget, Joints, Model,
    PathIk, PathOptions, SeedTable, Snap,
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
    let home = crate::control::daemon::home_joints(&model, &config.control)?;
    let stdin = std::io::stdin().lock();
    let mut out = BufWriter::new(std::io::stdout().lock());
    match args.command {
        KinCommand::Fk(_) => run_fk(&model, stdin, &mut out)?,
        KinCommand::Ik(_) => run_ik(&model, &home, stdin, &mut out)?,
        KinCommand::Check { json, .. } => {
            let check = model.design_check();
            let survey = model.branch_survey(SURVEY_SAMPLES);
            if json {
                serde_json::to_writer(
                    &mut out,
                    &CheckOut {
                        check: &check,
                        branches: &survey,
                    },
                )?;
                writeln!(out)?;
            } else {
                write_check_table(&check, &mut out)?;
                write_survey(&survey, model.tube_count(), &mut out)?;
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

/// Configurations `kin check` samples for its branch survey (about 0.1 s).
const SURVEY_SAMPLES: usize = 512;

#[derive(Serialize)]
struct CheckOut<'a> {
    #[serde(flatten)]
    check: &'a DesignCheck,
    branches: &'a BranchSurvey,
}

/// One `fk` input line.
#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct FkRequest {
    pub beta_mm: Vec<f64>,
    pub alpha_rad: Vec<f64>,
    #[serde(default)]
    pub theta_init_rad: Option<Vec<f64>>,
    /// Joints the cannula comes from (at rest there): the FK along the line from them.
    #[serde(default, alias = "initial")]
    pub path_from: Option<InitialJoints>,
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
    /// A second stable equilibrium exists at these joints.
    bistable: bool,
    #[serde(skip_serializing_if = "Option::is_none")]
    other_branch: Option<BranchOut>,
    #[serde(skip_serializing_if = "Option::is_none")]
    path: Option<PathOut>,
    #[serde(skip_serializing_if = "Option::is_none")]
    backbone_mm: Option<Vec<[f64; 3]>>,
}

/// The other stable equilibrium at the same joints.
#[derive(Debug, Serialize)]
struct BranchOut {
    tip_position_mm: [f64; 3],
    tip_direction: [f64; 3],
    tube_angles_rad: Vec<f64>,
    stability_margin: f64,
}

/// The walk from `path_from`.
#[derive(Debug, Serialize)]
struct PathOut {
    from_beta_mm: Vec<f64>,
    from_alpha_rad: Vec<f64>,
    /// Snaps passed on the way (the shape reported is the one after them).
    snaps: u32,
    #[serde(skip_serializing_if = "Option::is_none")]
    snap_at: Option<SnapOut>,
    min_stability_margin: f64,
}

/// Where a path leaves its branch.
#[derive(Debug, Serialize)]
struct SnapOut {
    /// Fraction of the path from its start (0) to its end (1).
    fraction: f64,
    beta_mm: Vec<f64>,
    alpha_rad: Vec<f64>,
    stability_margin: f64,
}

fn snap_out(s: &Snap) -> SnapOut {
    SnapOut {
        fraction: s.fraction,
        beta_mm: s.joints.beta().to_vec(),
        alpha_rad: s.joints.alpha().to_vec(),
        stability_margin: s.stability_margin,
    }
}

/// The other branch at `q`, if the search finds one.
fn other_branch(
    model: &Model,
    q: &Joints,
    sol: &ForwardSolution,
) -> anyhow::Result<Option<BranchOut>> {
    let found = model.other_branches(q, sol.theta())?;
    Ok(found.other.map(|o| {
        let p = o.position();
        let d = o.direction();
        BranchOut {
            tip_position_mm: [p.x, p.y, p.z],
            tip_direction: [d.x, d.y, d.z],
            tube_angles_rad: o.theta().to_vec(),
            stability_margin: o.stability_margin,
        }
    }))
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
    model.check_joints(&q)?;
    let (sol, path) = match &req.path_from {
        None => (model.forward(&q, req.theta_init_rad.as_deref())?, None),
        Some(from) => {
            if req.theta_init_rad.is_some() {
                anyhow::bail!(
                    "theta_init_rad and path_from exclude each other (path_from starts at rest)"
                );
            }
            let start = Joints::new(&from.beta_mm, &from.alpha_rad).context("path_from")?;
            model.check_joints(&start).context("path_from")?;
            let walk = model.follow_path_from_rest(&start, &q, &PathOptions::default(), true)?;
            let path = PathOut {
                from_beta_mm: start.beta().to_vec(),
                from_alpha_rad: start.alpha().to_vec(),
                snaps: walk.snaps,
                snap_at: walk.snap.as_ref().map(snap_out),
                min_stability_margin: walk.min_stability_margin,
            };
            (walk.solution, Some(path))
        }
    };
    let other = other_branch(model, &q, &sol)?;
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
        bistable: other.is_some(),
        other_branch: other,
        path,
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
    /// The equilibrium reached along the path from the start.
    tip: TipOut,
    /// Where the path starts: `initial` or `home`.
    path_start: &'static str,
    /// Smallest stability margin along the path (N mm / rad).
    min_stability_margin: f64,
    /// Where the path to a closer answer snaps (that answer was refused for it).
    #[serde(skip_serializing_if = "Option::is_none")]
    snap_at: Option<SnapOut>,
    bistable: bool,
    #[serde(skip_serializing_if = "Option::is_none")]
    other_branch: Option<BranchOut>,
}

/// What `ik` lines share: the home pose (the path start without `initial`) and the seeds.
pub struct IkSession<'m> {
    model: &'m Model,
    home: Joints,
    seeds: Option<SeedTable>,
}

/// Seeds of cold solves (about 40 ms to build, once, on the first line).
const SEED_SAMPLES: usize = 4096;

impl<'m> IkSession<'m> {
    /// `home`: the start of every path whose line has no `initial`.
    pub fn new(model: &'m Model, home: Joints) -> Self {
        IkSession {
            model,
            home,
            seeds: None,
        }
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
        let (start, path_start) = match &req.initial {
            Some(init) => {
                let q = Joints::new(&init.beta_mm, &init.alpha_rad).context("initial")?;
                model.check_joints(&q).context("initial")?;
                (q, "initial")
            }
            None => (self.home, "home"),
        };
        // The start at rest: its equilibrium from the straight configuration.
        let at_start = model.forward(&start, None)?;
        let seeds = self
            .seeds
            .get_or_insert_with(|| model.seed_table(SEED_SAMPLES));
        let answer: PathIk = model.inverse_on_path(
            &target,
            &start,
            at_start.theta(),
            Some(seeds),
            &IkOptions::default(),
            &PathOptions::default(),
        )?;
        let result = answer.result;
        let other = other_branch(model, &result.joints, &result.solution)?;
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
            path_start,
            min_stability_margin: answer.min_stability_margin,
            snap_at: answer.snap.as_ref().map(snap_out),
            bistable: other.is_some(),
            other_branch: other,
        };
        finite_line(&out)
    }
}

/// Runs `ik` over every line of `input`.
pub fn run_ik(
    model: &Model,
    home: &Joints,
    input: impl BufRead,
    out: &mut impl Write,
) -> std::io::Result<()> {
    let mut session = IkSession::new(model, *home);
    each_line(input, out, |line| session.line(line))
}

/// The branch survey under the design table.
fn write_survey(s: &BranchSurvey, n: usize, out: &mut impl Write) -> std::io::Result<()> {
    writeln!(
        out,
        "branches: {:.1} % of {} sampled configurations are bistable (a second stable \
         equilibrium: the shape depends on the way there); smallest stability margin {:.4} N mm/rad \
         at beta_mm {:?}, alpha_rad {:?}",
        100.0 * s.bistable_fraction,
        s.samples,
        s.min_stability_margin,
        &s.min_margin_beta_mm[..n],
        &s.min_margin_alpha_rad[..n],
    )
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
