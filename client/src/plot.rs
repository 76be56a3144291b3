//! `capsubot plot`: results from files or from the server, drawn by capsubot-plot.

use std::path::Path;

use capsubot_plot::{Labelled, thesis_figure};
use capsubot_sim::SimResult;

use crate::error::bad;

/// Loads each input (a result file, or else a job id on the server) and renders the figure
/// in the format the output's extension names.
pub async fn render(
    target: &crate::remote::Target,
    inputs: &[String],
    output: &Path,
    title: Option<&str>,
) -> anyhow::Result<Vec<u8>> {
    let ext = output
        .extension()
        .and_then(|e| e.to_str())
        .unwrap_or("")
        .to_ascii_lowercase();
    if ext != "svg" && ext != "png" {
        return Err(bad(format!(
            "{}: the output must end in .svg or .png",
            output.display()
        )));
    }
    let mut results: Vec<(String, SimResult)> = Vec::new();
    let mut remote = None;
    for input in inputs {
        let p = Path::new(input);
        if p.is_file() {
            let text = std::fs::read_to_string(p).map_err(|e| bad(format!("{input}: {e}")))?;
            let r: SimResult = serde_json::from_str(&text)
                .map_err(|e| bad(format!("{input}: not a capsubot result: {e}")))?;
            let label = p
                .file_stem()
                .and_then(|s| s.to_str())
                .unwrap_or(input)
                .to_string();
            results.push((label, r));
        } else {
            if remote.is_none() {
                remote = Some(target.connect().await?);
            }
            let rc = remote.as_mut().expect("connected above");
            let job = rc.job(input).await?;
            let body = rc
                .result(input, capsubot_proto::v1::ResultFormat::Json)
                .await?;
            let r: SimResult = serde_json::from_slice(&body)?;
            let label = if job.name.is_empty() {
                input.clone()
            } else {
                job.name
            };
            results.push((label, r));
        }
    }
    let runs: Vec<Labelled<'_>> = results
        .iter()
        .map(|(l, r)| Labelled {
            label: l,
            result: r,
            spec: None,
        })
        .collect();
    let default_title = if runs.len() == 1 {
        runs[0].label.to_string()
    } else {
        "comparison".to_string()
    };
    let fig = thesis_figure(title.unwrap_or(&default_title), &runs);
    Ok(if ext == "svg" {
        fig.to_svg().into_bytes()
    } else {
        fig.to_png()
            .map_err(|e| anyhow::anyhow!("rendering {}: {e}", output.display()))?
    })
}
