//! The calibrated configuration: the original file with the fitted values put in place, its
//! comments and layout kept (`toml_edit`), and a header comment saying when, from which file
//! and what changed.
//!
//! Fitted tube parameters go to their `[[tubes]]` keys. A fitted stage zero goes to the stage's
//! `[[axes]]` entry: the joint the controller reports is `counts / counts_per_mm + offset_mm`, so
//! the fitted offset is added to `offset_mm` (`offset_rad` for a rotary stage). The tracker pose
//! belongs to the measurement setup, not the robot: it is stated in the header comment only.

use std::time::SystemTime;

use toml_edit::{DocumentMut, Item, Table, Value};

use crate::config::Config;

use super::fit::CalibrationReport;
use super::params::ModelParameter;
use super::CalibrationError;

fn write_error(message: String) -> CalibrationError {
    CalibrationError::Write(message)
}

/// Sets `key` to `value`, keeping the comment and spacing around the old value.
fn set_number(table: &mut Table, key: &str, value: f64) {
    let decor = table
        .get(key)
        .and_then(Item::as_value)
        .map(|v| v.decor().clone());
    let mut v = Value::from(value);
    if let Some(d) = decor {
        *v.decor_mut() = d;
    }
    table[key] = Item::Value(v);
}

fn tube_table(doc: &mut DocumentMut, tube: usize) -> Result<&mut Table, CalibrationError> {
    doc.get_mut("tubes")
        .and_then(Item::as_array_of_tables_mut)
        .and_then(|a| a.get_mut(tube))
        .ok_or_else(|| {
            write_error(format!(
                "tubes[{tube}] is not a [[tubes]] table in the original file"
            ))
        })
}

fn axis_table<'a>(
    doc: &'a mut DocumentMut,
    tube: usize,
    kind: &str,
) -> Result<&'a mut Table, CalibrationError> {
    let missing = || {
        write_error(format!(
            "the file has no [[axes]] entry with tube = {} and kind = \"{kind}\" to hold the \
             fitted {} offset of that stage",
            tube + 1,
            if kind == "linear" {
                "extension"
            } else {
                "rotation"
            }
        ))
    };
    let axes = doc
        .get_mut("axes")
        .and_then(Item::as_array_of_tables_mut)
        .ok_or_else(missing)?;
    axes.iter_mut()
        .find(|t| {
            t.get("tube").and_then(Item::as_integer) == Some(tube as i64 + 1)
                && t.get("kind").and_then(Item::as_str) == Some(kind)
        })
        .ok_or_else(missing)
}

/// Checks that the fitted values have a place in the file (before the fit runs).
pub fn check_targets(original: &str, fit: &[ModelParameter]) -> Result<(), CalibrationError> {
    let mut doc: DocumentMut = original
        .parse()
        .map_err(|e| write_error(format!("the original is not valid TOML: {e}")))?;
    for p in fit {
        match *p {
            ModelParameter::ExtensionOffset(i) => {
                axis_table(&mut doc, i, "linear")?;
            }
            ModelParameter::RotationOffset(i) => {
                axis_table(&mut doc, i, "rotary")?;
            }
            _ => {
                tube_table(&mut doc, p.tube())?;
            }
        }
    }
    Ok(())
}

/// The calibrated configuration text; it is loaded with [`Config::from_toml_str`] before it is
/// returned, so what is written always loads.
pub fn calibrated_config(
    original: &str,
    report: &CalibrationReport,
    measurements_file: &str,
    when: SystemTime,
) -> Result<String, CalibrationError> {
    let mut doc: DocumentMut = original
        .parse()
        .map_err(|e| write_error(format!("the original is not valid TOML: {e}")))?;
    let mut changes = Vec::new();
    for par in &report.parameters {
        let Some(mp) = par.model_parameter else {
            continue;
        };
        let value = report.calibrated.get(mp);
        match mp {
            ModelParameter::Precurvature(i) => {
                set_number(tube_table(&mut doc, i)?, "precurvature_per_mm", value)
            }
            ModelParameter::Stiffness(i) => {
                set_number(tube_table(&mut doc, i)?, "youngs_modulus_gpa", value)
            }
            ModelParameter::Poisson(i) => {
                set_number(tube_table(&mut doc, i)?, "poisson_ratio", value)
            }
            ModelParameter::ExtensionOffset(i) | ModelParameter::RotationOffset(i) => {
                let (kind, key) = match mp {
                    ModelParameter::ExtensionOffset(_) => ("linear", "offset_mm"),
                    _ => ("rotary", "offset_rad"),
                };
                let table = axis_table(&mut doc, i, kind)?;
                let old = match table.get(key) {
                    None => 0.0,
                    Some(item) => item
                        .as_float()
                        .or_else(|| item.as_integer().map(|v| v as f64))
                        .ok_or_else(|| {
                            write_error(format!("axes: {key} of tube {} is not a number", i + 1))
                        })?,
                };
                set_number(table, key, old + value);
            }
        }
        let u = par
            .uncertainty
            .map(|u| format!(" +- {u:.3e}"))
            .unwrap_or_default();
        changes.push(format!(
            "#   {}: {} -> {}{u} {}",
            par.name,
            par.nominal.unwrap_or_default(),
            par.value,
            par.unit
        ));
    }
    let mut header = vec![format!(
        "# Calibrated by `cannula calibrate` at {} from {} ({} rows).",
        utc_timestamp(when),
        measurements_file,
        report.rows
    )];
    header.push(format!(
        "# Tip error RMS {:.3} -> {:.3} mm, max {:.3} -> {:.3} mm ({:.2} -> {:.2} % of {:.1} mm){}.",
        report.before.rms_mm,
        report.after.rms_mm,
        report.before.max_mm,
        report.after.max_mm,
        report.before.rms_percent_of_length,
        report.after.rms_percent_of_length,
        report.robot_length_mm,
        report
            .held_out
            .map(|h| format!("; held-out RMS {:.3} mm ({} folds)", h.errors.rms_mm, h.folds))
            .unwrap_or_default()
    ));
    if let Some(t) = &report.tracker_to_base {
        header.push(format!(
            "# Tracker to base (p_base = R p_tracker + t): rotation vector [{:.4}, {:.4}, {:.4}] deg, \
             t = [{:.3}, {:.3}, {:.3}] mm.",
            t.rotation_vector_deg[0],
            t.rotation_vector_deg[1],
            t.rotation_vector_deg[2],
            t.translation_mm[0],
            t.translation_mm[1],
            t.translation_mm[2]
        ));
    }
    header.push("# Fitted (nominal -> calibrated; stage offsets are added to the axes' offset_mm / offset_rad):".into());
    header.extend(changes);
    if !report.warnings.is_empty() {
        header.push("# Warnings of the fit:".into());
        header.extend(report.warnings.iter().map(|w| format!("#   {w}")));
    }
    let mut out = header.join("\n");
    out.push_str("\n\n");
    out.push_str(&doc.to_string());
    Config::from_toml_str(&out)
        .map_err(|e| write_error(format!("the calibrated configuration does not load: {e}")))?;
    Ok(out)
}

/// `YYYY-MM-DDTHH:MM:SSZ` (UTC), from the days-to-civil algorithm of H. Hinnant.
pub fn utc_timestamp(when: SystemTime) -> String {
    let secs = when
        .duration_since(SystemTime::UNIX_EPOCH)
        .map(|d| d.as_secs() as i64)
        .unwrap_or(0);
    let (days, rem) = (secs.div_euclid(86_400), secs.rem_euclid(86_400));
    let z = days + 719_468;
    let era = z.div_euclid(146_097);
    let doe = z - era * 146_097;
    let yoe = (doe - doe / 1460 + doe / 36_524 - doe / 146_096) / 365;
    let doy = doe - (365 * yoe + yoe / 4 - yoe / 100);
    let mp = (5 * doy + 2) / 153;
    let day = doy - (153 * mp + 2) / 5 + 1;
    let month = if mp < 10 { mp + 3 } else { mp - 9 };
    let year = yoe + era * 400 + i64::from(month <= 2);
    format!(
        "{year:04}-{month:02}-{day:02}T{:02}:{:02}:{:02}Z",
        rem / 3600,
        rem % 3600 / 60,
        rem % 60
    )
}

#[cfg(test)]
mod tests {
    use super::utc_timestamp;
    use std::time::{Duration, SystemTime};

    #[test]
    fn timestamps_are_civil_utc() {
        let at = |s| utc_timestamp(SystemTime::UNIX_EPOCH + Duration::from_secs(s));
        assert_eq!(at(0), "1970-01-01T00:00:00Z");
        // 2000-02-29 12:34:56 UTC (a leap day of a century year).
        assert_eq!(at(951_827_696), "2000-02-29T12:34:56Z");
        assert_eq!(at(1_798_761_599), "2026-12-31T23:59:59Z");
    }
}
