//! The measurement file: one row per measured pose, CSV with a header that carries the units.
//!
//! ```text
//! # frame: tracker            (or `base`: the positions are already in the robot's base frame)
//! beta1_mm,beta2_mm,beta3_mm,alpha1_rad,alpha2_rad,alpha3_rad,x_mm,y_mm,z_mm,path_start
//! -205.0,-150.0,-125.0,0.0,0.6,-0.5,12.1,-3.4,250.7,0
//! ```
//!
//! Columns are found by name, in any order: `beta{i}_mm` and `alpha{i}_rad` for tubes 1 (the
//! innermost) to n, the measured tip `x_mm,y_mm,z_mm`, optionally the measured tip direction
//! `dir_x,dir_y,dir_z` (a unit vector) and `path_start` (`1`: the robot came to this row from
//! the previous row's joints, so the model follows the equilibrium along that joint path; `0` or
//! absent: the equilibrium is taken from the straight configuration). Lines starting with `#`
//! are comments. Every error names the line and the column.

use nalgebra::Vector3;

use crate::kinematics::{Joints, Model, MAX_TUBES};

/// Largest coordinate accepted (mm): 100 m, far beyond any tracker's volume; it keeps sums of
/// squares finite.
pub const MAX_COORDINATE_MM: f64 = 1e5;
/// How far from 1 the norm of a measured direction may be before it is refused.
pub const DIRECTION_NORM_TOLERANCE: f64 = 0.05;

/// The frame the measured positions are given in.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize)]
#[serde(rename_all = "snake_case")]
pub enum Frame {
    /// The tracker's own frame: the rigid transform to the robot base is fitted.
    Tracker,
    /// The robot's base frame (front plate at the origin, z along the straight cannula).
    Base,
}

/// One measured pose.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Measurement {
    /// Line of the file (1-based), for messages.
    pub line: usize,
    /// The joints the stages reported (before any calibrated offset).
    pub joints: Joints,
    /// Measured tip position (mm, in the file's frame).
    pub position_mm: Vector3<f64>,
    /// Measured unit tip direction, when the file has one.
    pub direction: Option<Vector3<f64>>,
    /// The robot reached this row by a joint move from the previous row.
    pub path_from_previous: bool,
}

/// A parsed measurement file.
#[derive(Debug, Clone, PartialEq)]
pub struct Measurements {
    pub frame: Frame,
    pub rows: Vec<Measurement>,
}

/// Why a measurement file was refused; always names the place.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[non_exhaustive]
pub enum MeasurementError {
    #[error("the measurement file has no header line (expected columns like beta1_mm, alpha1_rad, x_mm)")]
    NoHeader,
    #[error("the measurement file has a header but no data rows")]
    NoRows,
    #[error("line {line}: {message}")]
    Header { line: usize, message: String },
    #[error("line {line}, column {column} (`{name}`): {message}")]
    Cell {
        line: usize,
        column: usize,
        name: String,
        message: String,
    },
    #[error("line {line}: {message}")]
    Row { line: usize, message: String },
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Column {
    Beta(usize),
    Alpha(usize),
    Position(usize),
    Direction(usize),
    PathStart,
}

/// The column a header name stands for, or why it is refused.
fn column_of(name: &str, n: usize) -> Result<Column, String> {
    let indexed =
        |prefix: &str, unit: &str, make: fn(usize) -> Column| -> Option<Result<Column, String>> {
            let rest = name.strip_prefix(prefix)?;
            let digits: String = rest.chars().take_while(|c| c.is_ascii_digit()).collect();
            if digits.is_empty() {
                return None;
            }
            let tube: usize = digits.parse().ok()?;
            let suffix = &rest[digits.len()..];
            if suffix != unit {
                return Some(Err(format!(
                    "wrong unit `{}`: {prefix}{tube} must be given as `{prefix}{tube}{unit}`",
                    suffix.trim_start_matches('_')
                )));
            }
            if tube == 0 || tube > n {
                return Some(Err(format!(
                    "tube {tube} does not exist: the configuration has tubes 1 to {n}"
                )));
            }
            Some(Ok(make(tube - 1)))
        };
    if let Some(c) = indexed("beta", "_mm", Column::Beta) {
        return c;
    }
    if let Some(c) = indexed("alpha", "_rad", Column::Alpha) {
        return c;
    }
    for (axis, letter) in ["x", "y", "z"].iter().enumerate() {
        if name == format!("{letter}_mm") {
            return Ok(Column::Position(axis));
        }
        if name == format!("dir_{letter}") {
            return Ok(Column::Direction(axis));
        }
        if let Some(unit) = name.strip_prefix(&format!("{letter}_")) {
            return Err(format!(
                "wrong unit `{unit}`: tip positions must be in mm (`{letter}_mm`)"
            ));
        }
    }
    if name == "path_start" {
        return Ok(Column::PathStart);
    }
    Err(format!(
        "unknown column; expected beta1_mm..beta{n}_mm, alpha1_rad..alpha{n}_rad, x_mm, y_mm, \
         z_mm, optionally dir_x, dir_y, dir_z and path_start"
    ))
}

/// Parses a measurement file for `model` (its tube count and joint limits).
pub fn parse(text: &str, model: &Model) -> Result<Measurements, MeasurementError> {
    let n = model.tube_count();
    let mut frame = Frame::Tracker;
    let mut lines = text
        .lines()
        .enumerate()
        .map(|(i, l)| (i + 1, l.trim()))
        .filter(|(_, l)| !l.is_empty());
    // Comments before the header may declare the frame.
    let (header_line, header) = loop {
        let Some((line, l)) = lines.next() else {
            return Err(MeasurementError::NoHeader);
        };
        if let Some(comment) = l.strip_prefix('#') {
            if let Some(value) = comment.trim().strip_prefix("frame:") {
                frame = match value.trim() {
                    "tracker" => Frame::Tracker,
                    "base" => Frame::Base,
                    other => {
                        return Err(MeasurementError::Header {
                            line,
                            message: format!(
                                "`# frame: {other}`: the frame is `tracker` or `base`"
                            ),
                        })
                    }
                };
            }
            continue;
        }
        break (line, l);
    };
    let names: Vec<&str> = header
        .split(',')
        .map(|s| s.trim().trim_matches('"'))
        .collect();
    let mut columns = Vec::with_capacity(names.len());
    for (c, name) in names.iter().enumerate() {
        let col = column_of(name, n).map_err(|message| MeasurementError::Cell {
            line: header_line,
            column: c + 1,
            name: name.to_string(),
            message,
        })?;
        if let Some(first) = columns.iter().position(|&x| x == col) {
            return Err(MeasurementError::Cell {
                line: header_line,
                column: c + 1,
                name: name.to_string(),
                message: format!("appears twice (also column {})", first + 1),
            });
        }
        columns.push(col);
    }
    let mut missing = Vec::new();
    for i in 0..n {
        if !columns.contains(&Column::Beta(i)) {
            missing.push(format!("beta{}_mm", i + 1));
        }
        if !columns.contains(&Column::Alpha(i)) {
            missing.push(format!("alpha{}_rad", i + 1));
        }
    }
    for (a, letter) in ["x", "y", "z"].iter().enumerate() {
        if !columns.contains(&Column::Position(a)) {
            missing.push(format!("{letter}_mm"));
        }
    }
    let directions = (0..3)
        .filter(|&a| columns.contains(&Column::Direction(a)))
        .count();
    if directions != 0 && directions != 3 {
        missing.extend(
            ["dir_x", "dir_y", "dir_z"]
                .iter()
                .enumerate()
                .filter(|(a, _)| !columns.contains(&Column::Direction(*a)))
                .map(|(_, s)| s.to_string()),
        );
    }
    if !missing.is_empty() {
        return Err(MeasurementError::Header {
            line: header_line,
            message: format!("missing column(s): {}", missing.join(", ")),
        });
    }

    let mut rows = Vec::new();
    for (line, l) in lines {
        if l.starts_with('#') {
            continue;
        }
        let cells: Vec<&str> = l.split(',').map(|s| s.trim().trim_matches('"')).collect();
        if cells.len() != columns.len() {
            return Err(MeasurementError::Row {
                line,
                message: format!(
                    "{} fields, the header has {} columns",
                    cells.len(),
                    columns.len()
                ),
            });
        }
        let mut beta = [0.0; MAX_TUBES];
        let mut alpha = [0.0; MAX_TUBES];
        let mut p = Vector3::zeros();
        let mut d = Vector3::zeros();
        let mut path = false;
        for (c, (cell, col)) in cells.iter().zip(&columns).enumerate() {
            let bad = |message: String| MeasurementError::Cell {
                line,
                column: c + 1,
                name: names[c].to_string(),
                message,
            };
            if *col == Column::PathStart {
                path = match *cell {
                    "1" | "true" => true,
                    "0" | "false" | "" => false,
                    other => return Err(bad(format!("`{other}` is not 0 or 1"))),
                };
                continue;
            }
            let v: f64 = cell
                .parse()
                .map_err(|_| bad(format!("`{cell}` is not a number")))?;
            if !v.is_finite() {
                return Err(bad(format!("{cell} is not a finite number")));
            }
            let limit = match col {
                // 16 turns: beyond any stage, and it bounds the continuation's steps per row.
                Column::Alpha(_) => 100.0,
                Column::Direction(_) => 1.0 + DIRECTION_NORM_TOLERANCE,
                _ => MAX_COORDINATE_MM,
            };
            if v.abs() > limit {
                return Err(bad(format!("{cell} is outside [-{limit}, {limit}]")));
            }
            match *col {
                Column::Beta(i) => beta[i] = v,
                Column::Alpha(i) => alpha[i] = v,
                Column::Position(a) => p[a] = v,
                Column::Direction(a) => d[a] = v,
                Column::PathStart => {}
            }
        }
        let direction = if directions == 3 {
            let norm = d.norm();
            if (norm - 1.0).abs() > DIRECTION_NORM_TOLERANCE {
                return Err(MeasurementError::Row {
                    line,
                    message: format!("dir_x, dir_y, dir_z has norm {norm:.4}, not a unit vector"),
                });
            }
            Some(d / norm)
        } else {
            None
        };
        if path && rows.is_empty() {
            return Err(MeasurementError::Row {
                line,
                message: "path_start = 1 on the first row: there is no previous row to start from"
                    .into(),
            });
        }
        let joints = Joints::new(&beta[..n], &alpha[..n]).map_err(|e| MeasurementError::Row {
            line,
            message: e.to_string(),
        })?;
        model
            .check_joints(&joints)
            .map_err(|e| MeasurementError::Row {
                line,
                message: format!("joints outside the configured limits: {e}"),
            })?;
        rows.push(Measurement {
            line,
            joints,
            position_mm: p,
            direction,
            path_from_previous: path,
        });
    }
    if rows.is_empty() {
        return Err(MeasurementError::NoRows);
    }
    Ok(Measurements { frame, rows })
}
