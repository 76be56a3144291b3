//! A simulation result's JSON document, stored apart: its records (everything but the series)
//! as JSON, and its series once, as the binary columns CSV and plots read (columns.rs). The
//! series are ~95 % of a document's bytes and nearly all of its formatting, so a job whose
//! JSON is never fetched (a batch) never formats them, and a stored result is about half the
//! size. A fetch splices the document back together, byte for byte what serde_json writes of
//! the whole result, without parsing anything.

use capsubot_sim::SimResult;
use capsubot_sim::result::{CycleRecord, EventRecord, SegmentRecord, Series, Summary};
use serde::{Deserialize, Serialize};

use crate::columns;

/// A result without its series: what the stored records hold. Its fields are `SimResult`'s
/// in `SimResult`'s order, so that its JSON is the document's without the last field; read
/// from a whole document, serde skips the series.
#[derive(Debug, Serialize, Deserialize)]
pub struct ResultRecords {
    pub spec_hash: String,
    /// Absent from records stored before results named their engine (revision 1).
    #[serde(default)]
    pub engine: capsubot_sim::Engine,
    pub summary: Summary,
    pub cycles: Vec<CycleRecord>,
    pub segments: Vec<SegmentRecord>,
    pub events: Vec<EventRecord>,
    pub warnings: Vec<String>,
}

impl ResultRecords {
    /// Splits a result into its records and its series, moving both. The destructuring names
    /// every field, so a field added to `SimResult` fails to compile here until it has a place.
    pub fn split(result: SimResult) -> (ResultRecords, Series) {
        let SimResult {
            spec_hash,
            engine,
            summary,
            cycles,
            segments,
            events,
            warnings,
            series,
        } = result;
        (
            ResultRecords {
                spec_hash,
                engine,
                summary,
                cycles,
                segments,
                events,
                warnings,
            },
            series,
        )
    }

    /// The result of these records and `series`: [`ResultRecords::split`] undone.
    pub fn join(self, series: Series) -> SimResult {
        let ResultRecords {
            spec_hash,
            engine,
            summary,
            cycles,
            segments,
            events,
            warnings,
        } = self;
        SimResult {
            spec_hash,
            engine,
            summary,
            cycles,
            segments,
            events,
            warnings,
            series,
        }
    }
}

/// The served document from the records' JSON (a JSON object) and the series' stored columns:
/// the records' fields, then `"series"`, as serde_json writes `SimResult`.
pub fn splice(records: &[u8], columns: &str, len: usize, blob: &[u8]) -> Result<Vec<u8>, String> {
    let Some((b'}', head)) = records.split_last() else {
        return Err("stored result records are not a JSON object".into());
    };
    let mut out = Vec::with_capacity(records.len() + 12);
    out.extend_from_slice(head);
    out.extend_from_slice(b",\"series\":");
    columns::write_json(columns, len, blob, &mut out)?;
    out.push(b'}');
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn run(example: &str) -> SimResult {
        let path = format!("{}/../examples/{example}", env!("CARGO_MANIFEST_DIR"));
        let spec =
            capsubot_sim::JobSpec::from_json(&std::fs::read_to_string(path).unwrap()).unwrap();
        capsubot_sim::simulate(&spec).unwrap()
    }

    /// The spliced document is serde_json's own bytes for the whole result: for a path job
    /// with LuGre bristles and its segments, and for one with the linear model's optional
    /// series.
    #[test]
    fn the_spliced_document_is_serde_json_of_the_result() {
        for example in ["thesis_triangle_lugre.json", "linear_comparison.json"] {
            let result = run(example);
            let whole = serde_json::to_vec(&result).unwrap();
            let records = result.cycles.len() + result.segments.len() + result.events.len();
            assert!(records > 0, "{example}: records to carry");
            let (records, series) = ResultRecords::split(result);
            let (cols, len, blob) = columns::encode(&series);
            let stored = serde_json::to_vec(&records).unwrap();
            assert!(
                stored.len() * 4 < whole.len(),
                "{example}: the series are most of it"
            );
            assert_eq!(
                splice(&stored, &cols, len, &blob).unwrap(),
                whole,
                "{example}"
            );
            let back: ResultRecords = serde_json::from_slice(&whole).unwrap();
            assert_eq!(serde_json::to_vec(&back).unwrap(), stored, "{example}");
        }
    }

    #[test]
    fn records_that_are_not_an_object_are_refused() {
        assert!(splice(b"[1]", "t", 0, &[]).is_err());
        assert!(splice(b"", "t", 0, &[]).is_err());
    }
}
