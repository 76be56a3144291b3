//! `capsubot fit`: friction identification in-process. Reads the fit file, loads a CSV named
//! by its `data` (relative to the fit file), runs the core's fit with progress on a
//! terminal, prints the estimates.

use std::io::IsTerminal;
use std::ops::ControlFlow;
use std::path::Path;

use capsubot_sim::fit::{self, FitObserver, FitProgress, FitSpec};
use serde_json::{Value, json};

use crate::error::bad;
use crate::local::{input_err, read_spec};

/// Reads a fit file, with `data` either inline or the name of a CSV file (header
/// `t,capsule_position[,inner_position]`, other columns ignored, so that a capsubot series
/// CSV works as it is).
pub fn load(source: &str) -> anyhow::Result<FitSpec> {
    let text = read_spec(source)?;
    let mut doc: Value =
        serde_json::from_str(&text).map_err(|e| bad(format!("{source}: invalid JSON: {e}")))?;
    if let Some(name) = doc.get("data").and_then(Value::as_str) {
        let base = if source == "-" {
            Path::new(".")
        } else {
            Path::new(source).parent().unwrap_or(Path::new("."))
        };
        let path = base.join(name);
        let csv = std::fs::read_to_string(&path)
            .map_err(|e| bad(format!("{source}: data: {}: {e}", path.display())))?;
        doc["data"] = read_csv(&csv).map_err(|e| bad(format!("{source}: data: {name}: {e}")))?;
    }
    FitSpec::from_json(&doc.to_string()).map_err(input_err(source))
}

/// The data columns of a CSV file (RFC 4180 by the `csv` crate: quoted fields and header
/// names, CRLF or LF line ends, a UTF-8 byte-order mark, blank lines ignored).
fn read_csv(text: &str) -> Result<Value, String> {
    let text = text.strip_prefix('\u{feff}').unwrap_or(text);
    let mut reader = csv::ReaderBuilder::new()
        .trim(csv::Trim::All)
        .flexible(true)
        .from_reader(text.as_bytes());
    let header: Vec<String> = reader
        .headers()
        .map_err(|e| e.to_string())?
        .iter()
        .map(String::from)
        .collect();
    if header.iter().all(String::is_empty) {
        return Err("the file is empty".into());
    }
    let col = |name: &str| header.iter().position(|h| h == name);
    let t = col("t").ok_or("no column t")?;
    let x = col("capsule_position").ok_or("no column capsule_position")?;
    let xi = col("inner_position");
    let (mut ts, mut xs, mut xis) = (Vec::new(), Vec::new(), Vec::new());
    for record in reader.records() {
        let record = record.map_err(|e| e.to_string())?;
        let line = record.position().map_or(0, |p| p.line());
        let num = |i: usize, name: &str| -> Result<f64, String> {
            record
                .get(i)
                .and_then(|c| c.parse::<f64>().ok())
                .ok_or_else(|| format!("line {line}: {name} is not a number"))
        };
        ts.push(num(t, "t")?);
        xs.push(num(x, "capsule_position")?);
        if let Some(i) = xi {
            xis.push(num(i, "inner_position")?);
        }
    }
    let mut data = json!({"t": ts, "capsule_position": xs});
    if xi.is_some() {
        data["inner_position"] = json!(xis);
    }
    Ok(data)
}

/// One line of progress per iteration on a terminal.
struct Lines;

impl FitObserver for Lines {
    fn on_iteration(&mut self, p: &FitProgress) -> ControlFlow<()> {
        eprintln!(
            "iteration {}/{}: cost {:.6e} m^2, {} simulations",
            p.iteration, p.max_iterations, p.cost, p.evaluations
        );
        ControlFlow::Continue(())
    }
}

/// Runs the fit locally and returns the result as indented JSON.
pub fn run(source: &str) -> anyhow::Result<String> {
    let spec = load(source)?.normalize().map_err(input_err(source))?;
    let result = if std::io::stderr().is_terminal() {
        fit::fit_with(&spec, &mut Lines)
    } else {
        fit::fit(&spec)
    }
    .map_err(input_err(source))?;
    Ok(serde_json::to_string_pretty(&result)?)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A spreadsheet's export: a byte-order mark, CRLF line ends, quoted header names, an
    /// extra quoted column with a comma, and a blank last line.
    #[test]
    fn a_data_file_as_spreadsheets_write_it_is_read() {
        let text = "\u{feff}\"t\",\"note\",\"capsule_position\"\r\n0,\"a, b\",0.5\r\n0.01,\"say \"\"hi\"\"\",0.25\r\n\r\n";
        let data = read_csv(text).unwrap();
        assert_eq!(
            data,
            json!({"t": [0.0, 0.01], "capsule_position": [0.5, 0.25]})
        );
        let err = read_csv("t,capsule_position\n0,x\n").unwrap_err();
        assert!(
            err.contains("line 2") && err.contains("capsule_position"),
            "{err}"
        );
        assert_eq!(read_csv("").unwrap_err(), "the file is empty");
        assert_eq!(read_csv("x,y\n1,2\n").unwrap_err(), "no column t");
    }
}
