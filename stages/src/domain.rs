//! The `domain` axis as a number. Axis values may be integers (a slider index), floats (a
//! position in cm, a lever arm in m) or strings (a mission's name); the methods that need a
//! number (CIDA's and PCIDA's index, `labelled: k`, the seen/unseen split, correlations with
//! the distance between domains) take the value itself, ordered numerically.

use std::sync::Arc;

use arrow_array::{ArrayRef, Float64Array, Int64Array};
use arrow_schema::DataType;
use xslider_pipeline::{InputArtifacts, ParamValue, StageError};

/// The domain of an input: the number its `domain` axis holds.
pub(crate) fn input_domain(input: &InputArtifacts) -> Result<f64, StageError> {
    match input.axes.get("domain") {
        Some(ParamValue::Int(d)) => Ok(*d as f64),
        Some(ParamValue::Float(d)) => Ok(*d),
        Some(other) => Err(StageError::bad_input(format!(
            "input `{}` has domain `{other}`, which is not a number: this stage orders and \
             indexes domains by their value, so the `domain` axis must hold numbers (a slider \
             index, a position); gather a string axis under another name",
            input.source
        ))),
        None => Err(StageError::bad_input(format!(
            "input `{}` has no `domain` axis: gather the segmentations over `domain`",
            input.source
        ))),
    }
}

/// The distinct domains of some inputs, in numeric order (a domain gathered with several
/// missions once).
pub(crate) fn distinct_domains<'a>(
    inputs: impl IntoIterator<Item = &'a InputArtifacts>,
) -> Result<Vec<f64>, StageError> {
    let mut domains = inputs
        .into_iter()
        .map(input_domain)
        .collect::<Result<Vec<_>, _>>()?;
    domains.sort_by(f64::total_cmp);
    domains.dedup();
    Ok(domains)
}

/// A table column of domains: integers where every domain of the table is whole (`whole`,
/// from [`all_whole`] over them all, so that a table's domain columns share one type), numbers
/// otherwise.
pub(crate) fn domain_column(values: Vec<f64>, whole: bool) -> (DataType, ArrayRef) {
    if whole {
        let ints: Vec<i64> = values.iter().map(|d| *d as i64).collect();
        (DataType::Int64, Arc::new(Int64Array::from(ints)))
    } else {
        (DataType::Float64, Arc::new(Float64Array::from(values)))
    }
}

/// A domain as metric names and messages show it: whole values without a decimal point, as
/// the axis value is shown in node ids.
pub(crate) fn domain_label(domain: f64) -> String {
    format!("{domain}")
}

/// Whether every domain is a whole number (the tables' domain columns are then integers).
pub(crate) fn all_whole(domains: &[f64]) -> bool {
    domains.iter().all(|d| d.fract() == 0.0 && d.abs() < 9.0e15)
}

/// Writes a whole number as an integer, so that a model card's domain index reads as it did
/// when domains could only be integers.
pub(crate) fn serialize_number<S: serde::Serializer>(x: &f64, s: S) -> Result<S::Ok, S::Error> {
    if all_whole(&[*x]) {
        s.serialize_i64(*x as i64)
    } else {
        s.serialize_f64(*x)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::collections::BTreeMap;

    fn input(value: Option<ParamValue>) -> InputArtifacts {
        InputArtifacts {
            source: "segments[domain=x]".into(),
            axes: value
                .map(|v| BTreeMap::from([("domain".to_owned(), v)]))
                .unwrap_or_default(),
            artifacts: BTreeMap::new(),
        }
    }

    #[test]
    fn domains_are_numbers_or_a_clear_error() {
        assert_eq!(input_domain(&input(Some(ParamValue::Int(3)))).unwrap(), 3.0);
        assert_eq!(
            input_domain(&input(Some(ParamValue::Float(2.5)))).unwrap(),
            2.5
        );
        let e = input_domain(&input(Some(ParamValue::Str("front".into())))).unwrap_err();
        assert!(
            e.to_string()
                .contains("domain `front`, which is not a number"),
            "{e}"
        );
        let e = input_domain(&input(None)).unwrap_err();
        assert!(e.to_string().contains("no `domain` axis"), "{e}");
    }

    #[test]
    fn whole_domains_read_as_integers() {
        assert_eq!(domain_label(3.0), "3");
        assert_eq!(domain_label(-0.4), "-0.4");
        #[derive(serde::Serialize)]
        struct N(#[serde(serialize_with = "serialize_number")] f64);
        assert_eq!(serde_json::to_string(&N(4.0)).unwrap(), "4");
        assert_eq!(serde_json::to_string(&N(0.25)).unwrap(), "0.25");
    }
}
