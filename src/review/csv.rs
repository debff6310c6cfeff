//! `--csv DIR`: one CSV file per topic, one column per field, for spreadsheets and pandas.
//!
//! Every row starts with `log_time_ns` (ns since the Unix epoch) and `t_s` (seconds from the
//! first control cycle). Arrays become numbered columns named after the tubes and drives of the
//! first message; `null` (NaN) values are empty cells. Files are written as the messages stream
//! by, so memory stays flat however long the run.

use std::collections::BTreeMap;
use std::fs::File;
use std::io::{BufWriter, Write};
use std::path::{Path, PathBuf};

use super::messages;
use super::reader::{Msg, Topic};
use super::ReviewError;

/// Writes CSV files into a directory.
pub struct CsvExport {
    dir: PathBuf,
    origin_ns: u64,
    tube_names: Vec<String>,
    files: BTreeMap<String, TopicCsv>,
    line: String,
}

struct TopicCsv {
    path: PathBuf,
    out: BufWriter<File>,
    /// Tubes and drives in the header (states only).
    tubes: usize,
    drives: usize,
    rows: u64,
}

/// The file name of a topic: `/cannula/state` -> `state.csv`.
pub fn file_name(topic: &str) -> String {
    let t = topic.strip_prefix("/cannula/").unwrap_or(topic);
    let mut name: String = t
        .trim_start_matches('/')
        .chars()
        .map(|c| {
            if c.is_ascii_alphanumeric() || c == '-' || c == '_' {
                c
            } else {
                '_'
            }
        })
        .collect();
    if name.is_empty() {
        name.push_str("topic");
    }
    name.push_str(".csv");
    name
}

/// Appends a CSV field, quoted when it needs to be.
fn field(line: &mut String, s: &str) {
    if !line.is_empty() {
        line.push(',');
    }
    if s.contains([',', '"', '\n', '\r']) {
        line.push('"');
        line.push_str(&s.replace('"', "\"\""));
        line.push('"');
    } else {
        line.push_str(s);
    }
}

fn num(line: &mut String, v: f64) {
    use std::fmt::Write as _;
    line.push(',');
    if v.is_finite() {
        let _ = write!(line, "{v}");
    }
}

fn int(line: &mut String, v: impl std::fmt::Display) {
    use std::fmt::Write as _;
    line.push(',');
    let _ = write!(line, "{v}");
}

impl CsvExport {
    /// Creates `dir` if needed. Files are created as their topics appear.
    pub fn new(dir: &Path, origin_ns: u64, tube_names: Vec<String>) -> Result<Self, ReviewError> {
        std::fs::create_dir_all(dir).map_err(|source| ReviewError::Write {
            path: dir.to_path_buf(),
            source,
        })?;
        Ok(CsvExport {
            dir: dir.to_path_buf(),
            origin_ns,
            tube_names,
            files: BTreeMap::new(),
            line: String::with_capacity(1024),
        })
    }

    fn tube(&self, i: usize) -> String {
        self.tube_names
            .get(i)
            .cloned()
            .unwrap_or_else(|| format!("tube{}", i + 1))
    }

    fn header(&self, kind: Topic, data: &[u8]) -> (String, usize, usize) {
        let mut h = String::from("log_time_ns,t_s");
        let mut add = |s: &str| {
            h.push(',');
            h.push_str(s);
        };
        let (mut tubes, mut drives) = (0, 0);
        match kind {
            Topic::State => {
                if let Ok(s) = messages::parse_state(data) {
                    tubes = s.tubes();
                    drives = s.drives.len;
                }
                add("cycle");
                add("lateness_ns");
                add("mode");
                for group in ["measured", "commanded"] {
                    for i in 0..tubes {
                        add(&format!("{group}_translation_mm_{}", self.tube(i)));
                    }
                    for i in 0..tubes {
                        add(&format!("{group}_rotation_rad_{}", self.tube(i)));
                    }
                }
                for pose in ["tip_measured", "tip_target"] {
                    for c in ["x_mm", "y_mm", "z_mm", "qx", "qy", "qz", "qw"] {
                        add(&format!("{pose}_{c}"));
                    }
                }
                for c in [
                    "ik_iterations",
                    "ik_residual",
                    "stability_margin",
                    "max_strain",
                ] {
                    add(c);
                }
                for d in 0..drives {
                    for c in ["node", "statusword", "state", "position"] {
                        add(&format!("drive{}_{c}", d + 1));
                    }
                }
            }
            Topic::Can => {
                for c in ["direction", "id", "len", "data"] {
                    add(c);
                }
            }
            Topic::Events => {
                for c in ["level", "level_name", "name", "message", "file", "line"] {
                    add(c);
                }
            }
            Topic::Command => {
                for c in ["cmd", "id", "ok", "error", "request", "reply"] {
                    add(c);
                }
            }
            Topic::Tf => {
                for c in [
                    "parent_frame_id",
                    "child_frame_id",
                    "x_m",
                    "y_m",
                    "z_m",
                    "qx",
                    "qy",
                    "qz",
                    "qw",
                ] {
                    add(c);
                }
            }
            Topic::Backbone => {
                for c in ["entity", "line", "point", "x_m", "y_m", "z_m"] {
                    add(c);
                }
            }
            Topic::Recorder => {
                for c in [
                    "state_dropped",
                    "can_dropped",
                    "event_dropped",
                    "async_dropped",
                    "state_written",
                    "can_written",
                    "messages_written",
                ] {
                    add(c);
                }
            }
            Topic::Other => {
                add("sequence");
                add("data");
            }
        }
        (h, tubes, drives)
    }

    /// Writes the rows of one message.
    pub fn add(&mut self, m: Msg<'_>) -> Result<(), ReviewError> {
        let kind = m.channel.kind;
        if !self.files.contains_key(&m.channel.topic) {
            let path = self.dir.join(file_name(&m.channel.topic));
            let file = File::create(&path).map_err(|source| ReviewError::Write {
                path: path.clone(),
                source,
            })?;
            let (header, tubes, drives) = self.header(kind, m.data);
            let mut out = BufWriter::with_capacity(256 * 1024, file);
            writeln!(out, "{header}").map_err(|source| ReviewError::Write {
                path: path.clone(),
                source,
            })?;
            self.files.insert(
                m.channel.topic.clone(),
                TopicCsv {
                    path,
                    out,
                    tubes,
                    drives,
                    rows: 0,
                },
            );
        }
        let mut line = std::mem::take(&mut self.line);
        line.clear();
        let t = m.header.log_time;
        let rel = (t as i128 - self.origin_ns as i128) as f64 * 1e-9;
        let prefix = |line: &mut String| {
            use std::fmt::Write as _;
            let _ = write!(line, "{t},{rel:.6}");
        };
        let f = self
            .files
            .get_mut(&m.channel.topic)
            .expect("inserted above");
        let mut rows = 0u64;
        let mut push_row = |line: &mut String, out: &mut BufWriter<File>| {
            line.push('\n');
            rows += 1;
            out.write_all(line.as_bytes())
        };
        let written = match kind {
            Topic::State => match messages::parse_state(m.data) {
                Ok(s) => {
                    prefix(&mut line);
                    int(&mut line, s.cycle);
                    int(&mut line, s.lateness_ns);
                    field(&mut line, &s.mode);
                    for j in [&s.measured, &s.commanded] {
                        for i in 0..f.tubes {
                            num(
                                &mut line,
                                j.translation_mm.items.get(i).map_or(f64::NAN, |v| v.0),
                            );
                        }
                        for i in 0..f.tubes {
                            num(
                                &mut line,
                                j.rotation_rad.items.get(i).map_or(f64::NAN, |v| v.0),
                            );
                        }
                    }
                    for p in [&s.tip_measured, &s.tip_target] {
                        for v in p.position_mm.array() {
                            num(&mut line, v);
                        }
                        for v in p.orientation.array() {
                            num(&mut line, v);
                        }
                    }
                    int(&mut line, s.ik.iterations);
                    num(&mut line, s.ik.residual);
                    num(&mut line, s.stability_margin);
                    num(&mut line, s.max_strain);
                    for d in 0..f.drives {
                        if d < s.drives.len {
                            let dr = &s.drives.items[d];
                            int(&mut line, dr.node);
                            int(&mut line, format_args!("0x{:04X}", dr.statusword));
                            field(&mut line, dr.state.as_str());
                            int(&mut line, dr.position);
                        } else {
                            line.push_str(",,,,");
                        }
                    }
                    push_row(&mut line, &mut f.out)
                }
                Err(_) => Ok(()),
            },
            Topic::Can => match serde_json::from_slice::<messages::CanFrame>(m.data) {
                Ok(c) => {
                    use std::fmt::Write as _;
                    prefix(&mut line);
                    field(&mut line, &c.direction);
                    int(&mut line, format_args!("0x{:03X}", c.id));
                    int(&mut line, c.len);
                    line.push(',');
                    for (k, b) in c.data.as_slice().iter().enumerate() {
                        if k > 0 {
                            line.push(' ');
                        }
                        let _ = write!(line, "{b:02X}");
                    }
                    push_row(&mut line, &mut f.out)
                }
                Err(_) => Ok(()),
            },
            Topic::Events => match serde_json::from_slice::<messages::Log>(m.data) {
                Ok(e) => {
                    prefix(&mut line);
                    int(&mut line, e.level);
                    field(&mut line, super::summary::level_name(e.level));
                    field(&mut line, &e.name);
                    field(&mut line, &e.message);
                    field(&mut line, &e.file);
                    int(&mut line, e.line);
                    push_row(&mut line, &mut f.out)
                }
                Err(_) => Ok(()),
            },
            Topic::Command => match serde_json::from_slice::<messages::Command>(m.data) {
                Ok(c) => {
                    prefix(&mut line);
                    let s = |v: Option<&serde_json::Value>| match v {
                        None | Some(serde_json::Value::Null) => String::new(),
                        Some(serde_json::Value::String(s)) => s.clone(),
                        Some(v) => v.to_string(),
                    };
                    field(&mut line, &s(c.request.get("cmd")));
                    field(&mut line, &s(c.request.get("id")));
                    field(&mut line, &s(c.reply.get("ok")));
                    field(&mut line, &s(c.reply.get("error")));
                    field(&mut line, &c.request.to_string());
                    field(&mut line, &c.reply.to_string());
                    push_row(&mut line, &mut f.out)
                }
                Err(_) => Ok(()),
            },
            Topic::Tf => match serde_json::from_slice::<messages::FrameTransforms>(m.data) {
                Ok(tf) => {
                    let mut r = Ok(());
                    for x in &tf.transforms {
                        line.clear();
                        prefix(&mut line);
                        field(&mut line, &x.parent_frame_id);
                        field(&mut line, &x.child_frame_id);
                        for v in x.translation.array() {
                            num(&mut line, v);
                        }
                        for v in x.rotation.array() {
                            num(&mut line, v);
                        }
                        r = r.and(push_row(&mut line, &mut f.out));
                    }
                    r
                }
                Err(_) => Ok(()),
            },
            Topic::Backbone => match serde_json::from_slice::<messages::SceneUpdate>(m.data) {
                Ok(scene) => {
                    let mut r = Ok(());
                    for e in &scene.entities {
                        for (li, l) in e.lines.iter().enumerate() {
                            for (pi, p) in l.points.iter().enumerate() {
                                line.clear();
                                prefix(&mut line);
                                field(&mut line, &e.id);
                                int(&mut line, li);
                                int(&mut line, pi);
                                for v in p.array() {
                                    num(&mut line, v);
                                }
                                r = r.and(push_row(&mut line, &mut f.out));
                            }
                        }
                    }
                    r
                }
                Err(_) => Ok(()),
            },
            Topic::Recorder => match serde_json::from_slice::<messages::RecorderStats>(m.data) {
                Ok(s) => {
                    prefix(&mut line);
                    for v in [
                        s.state_dropped,
                        s.can_dropped,
                        s.event_dropped,
                        s.async_dropped,
                        s.state_written,
                        s.can_written,
                        s.messages_written,
                    ] {
                        int(&mut line, v);
                    }
                    push_row(&mut line, &mut f.out)
                }
                Err(_) => Ok(()),
            },
            Topic::Other => {
                prefix(&mut line);
                int(&mut line, m.header.sequence);
                field(&mut line, &String::from_utf8_lossy(m.data));
                push_row(&mut line, &mut f.out)
            }
        };
        f.rows += rows;
        self.line = line;
        written.map_err(|source| ReviewError::Write {
            path: f.path.clone(),
            source,
        })
    }

    /// Flushes every file; returns `(path, rows)` per topic.
    pub fn finish(self) -> Result<Vec<(PathBuf, u64)>, ReviewError> {
        let mut out = Vec::new();
        for (_, mut f) in self.files {
            f.out.flush().map_err(|source| ReviewError::Write {
                path: f.path.clone(),
                source,
            })?;
            out.push((f.path, f.rows));
        }
        Ok(out)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn fields_are_quoted_only_when_needed() {
        let mut l = String::new();
        field(&mut l, "plain");
        field(&mut l, "a, b");
        field(&mut l, "say \"hi\"");
        assert_eq!(l, "plain,\"a, b\",\"say \"\"hi\"\"\"");
        let mut l = String::from("x");
        num(&mut l, f64::NAN);
        num(&mut l, 1.5);
        assert_eq!(l, "x,,1.5");
    }

    #[test]
    fn topic_file_names() {
        assert_eq!(file_name("/cannula/state"), "state.csv");
        assert_eq!(file_name("/other/thing"), "other_thing.csv");
    }
}
