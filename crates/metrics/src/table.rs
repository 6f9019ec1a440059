//! Per-object YCB-Video AUC tables (VOCap and exact area), with the pooled "ALL" row
//! and the class-mean "MEAN" row.

use std::collections::BTreeMap;
use std::fmt::Write as _;

use serde::Serialize;

use crate::{exact_auc, vocap_auc};

/// ADD-S threshold of the "ADD-S < 2 cm" column, metres.
const TWO_CM: f64 = 0.02;

/// The evaluation result of one GT instance, distances in metres.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct InstanceResult {
    pub obj_id: u32,
    pub name: String,
    /// ADD-S (m); `None` = no pose found, counted as a failure (infinite distance).
    pub adds: Option<f64>,
    /// ADD (m); `None` = no pose found (or not computed for a symmetric object, whose
    /// ADD(S) uses `adds`).
    pub add: Option<f64>,
    /// Whether ADD(S) uses ADD-S for this object (e.g. FFB6D's `ycb_sym_cls_ids`).
    pub symmetric: bool,
}

impl InstanceResult {
    /// ADD-S distance (m), `∞` for a miss.
    pub fn adds_or_inf(&self) -> f64 {
        self.adds.unwrap_or(f64::INFINITY)
    }

    /// ADD(S) distance (m): ADD-S for symmetric objects, ADD otherwise; `∞` for a miss.
    pub fn add_s_or_inf(&self) -> f64 {
        if self.symmetric { self.adds } else { self.add }.unwrap_or(f64::INFINITY)
    }
}

/// One row of an [`AucTable`]. AUCs and the 2 cm rate are percentages.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct AucRow {
    /// Object id; `None` for the "ALL" and "MEAN" rows.
    pub obj_id: Option<u32>,
    pub name: String,
    /// Number of instances (including misses).
    pub n: usize,
    /// VOCap AUC of ADD-S (every object uses ADD-S).
    pub adds_auc: f64,
    /// VOCap AUC of ADD(S) (ADD-S for symmetric objects, ADD otherwise).
    pub add_s_auc: f64,
    /// Exact-area AUC of ADD-S.
    pub adds_auc_exact: f64,
    /// Exact-area AUC of ADD(S).
    pub add_s_auc_exact: f64,
    /// Percentage of instances with ADD-S < 2 cm (strict; misses count as failures).
    pub adds_lt_2cm: f64,
}

impl AucRow {
    fn from_instances(
        obj_id: Option<u32>,
        name: String,
        inst: &[&InstanceResult],
        max: f64,
    ) -> Self {
        let adds: Vec<f64> = inst.iter().map(|r| r.adds_or_inf()).collect();
        let add_s: Vec<f64> = inst.iter().map(|r| r.add_s_or_inf()).collect();
        let n = inst.len();
        let lt = adds.iter().filter(|d| **d < TWO_CM).count();
        AucRow {
            obj_id,
            name,
            n,
            adds_auc: vocap_auc(&adds, max),
            add_s_auc: vocap_auc(&add_s, max),
            adds_auc_exact: exact_auc(&adds, max),
            add_s_auc_exact: exact_auc(&add_s, max),
            adds_lt_2cm: if n == 0 { 0.0 } else { 100.0 * lt as f64 / n as f64 },
        }
    }
}

/// Per-object AUC table of a YCB-Video style evaluation.
///
/// - `rows`: one per object id (ascending), AUCs over that object's instances;
/// - `all`: every instance pooled into one curve ("All objects", PoseCNN's number);
/// - `mean`: unweighted mean over objects of the per-object values (FFB6D's
///   "Average of all objects"); `NaN` when there are no objects.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct AucTable {
    /// AUC range (m), 0.1 in the standard protocol.
    pub max: f64,
    rows: Vec<AucRow>,
    all: AucRow,
    mean: AucRow,
}

impl AucTable {
    /// Builds the table from per-instance results (metres) with AUC range `max` (m).
    /// A non-finite or non-positive `max` gives `NaN` AUCs (see [`vocap_auc`]).
    pub fn from_results(results: &[InstanceResult], max: f64) -> Self {
        let mut by_obj: BTreeMap<u32, Vec<&InstanceResult>> = BTreeMap::new();
        for r in results {
            by_obj.entry(r.obj_id).or_default().push(r);
        }
        let rows: Vec<AucRow> = by_obj
            .iter()
            .map(|(id, inst)| {
                let name = inst.first().map(|r| r.name.clone()).unwrap_or_default();
                AucRow::from_instances(Some(*id), name, inst, max)
            })
            .collect();
        let every: Vec<&InstanceResult> = results.iter().collect();
        let all = AucRow::from_instances(None, "ALL".to_string(), &every, max);
        let k = rows.len() as f64;
        let avg = |f: fn(&AucRow) -> f64| rows.iter().map(f).sum::<f64>() / k;
        let mean = AucRow {
            obj_id: None,
            name: "MEAN".to_string(),
            n: results.len(),
            adds_auc: avg(|r| r.adds_auc),
            add_s_auc: avg(|r| r.add_s_auc),
            adds_auc_exact: avg(|r| r.adds_auc_exact),
            add_s_auc_exact: avg(|r| r.add_s_auc_exact),
            adds_lt_2cm: avg(|r| r.adds_lt_2cm),
        };
        AucTable { max, rows, all, mean }
    }

    /// Per-object rows, ascending object id.
    pub fn rows(&self) -> &[AucRow] {
        &self.rows
    }

    /// The pooled row: all instances in one curve (PoseCNN's "All objects").
    pub fn all(&self) -> &AucRow {
        &self.all
    }

    /// The class-mean row: mean of the per-object values.
    pub fn mean(&self) -> &AucRow {
        &self.mean
    }

    /// A Markdown table (per-object rows, then ALL and MEAN) with a one-line legend.
    pub fn to_markdown(&self) -> String {
        let mut s = String::new();
        let _ = writeln!(
            s,
            "AUC up to {} m (VOCap, as PoseCNN/FFB6D; \"exact\" = exact area). ALL = every \
             instance pooled into one curve (PoseCNN's \"All objects\"); MEAN = mean of the \
             per-object values (\"Average of all objects\").",
            self.max
        );
        let _ = writeln!(s);
        let _ = writeln!(
            s,
            "| id | object | n | ADD-S AUC | ADD(S) AUC | ADD-S AUC exact | ADD(S) AUC exact | ADD-S < 2 cm |"
        );
        let _ = writeln!(s, "|---:|---|---:|---:|---:|---:|---:|---:|");
        for r in self.rows.iter().chain([&self.all, &self.mean]) {
            let id = r.obj_id.map(|i| i.to_string()).unwrap_or_default();
            let _ = writeln!(
                s,
                "| {} | {} | {} | {:.2} | {:.2} | {:.2} | {:.2} | {:.2} |",
                id,
                r.name.replace('|', "\\|"),
                r.n,
                r.adds_auc,
                r.add_s_auc,
                r.adds_auc_exact,
                r.add_s_auc_exact,
                r.adds_lt_2cm
            );
        }
        s
    }
}
