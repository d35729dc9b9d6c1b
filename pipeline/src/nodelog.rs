//! One log file per node execution. The engine writes each execution's header and outcome to
//! it directly; with [`NodeLogLayer`] installed, every `tracing` event a stage emits inside its
//! node's span lands there too.

use std::fs::{File, OpenOptions};
use std::io::Write;
use std::path::Path;
use std::sync::{Arc, Mutex};

use tracing::field::{Field, Visit};
use tracing::span::{Attributes, Id};
use tracing::{Event, Subscriber};
use tracing_subscriber::layer::Context;
use tracing_subscriber::registry::LookupSpan;
use tracing_subscriber::Layer;

/// The name of the span the engine opens around each stage run.
pub const NODE_SPAN: &str = "xslider_node";

#[derive(Clone)]
pub(crate) struct NodeLog(Arc<Mutex<File>>);

impl NodeLog {
    pub(crate) fn open(path: &Path) -> std::io::Result<NodeLog> {
        if let Some(dir) = path.parent() {
            std::fs::create_dir_all(dir)?;
        }
        let file = OpenOptions::new().create(true).append(true).open(path)?;
        Ok(NodeLog(Arc::new(Mutex::new(file))))
    }

    pub(crate) fn line(&self, level: &str, message: &str) {
        let now = xslider_store::utc_timestamp(xslider_store::now_ms());
        if let Ok(mut file) = self.0.lock() {
            let _ = writeln!(file, "{now} {level:5} {message}");
        }
    }
}

/// Routes events inside a node's span to that node's log file.
pub struct NodeLogLayer;

struct LogPathVisitor(Option<String>);

impl Visit for LogPathVisitor {
    fn record_str(&mut self, field: &Field, value: &str) {
        if field.name() == "log_path" {
            self.0 = Some(value.to_owned());
        }
    }
    fn record_debug(&mut self, field: &Field, value: &dyn std::fmt::Debug) {
        if field.name() == "log_path" {
            self.0 = Some(format!("{value:?}").trim_matches('"').to_owned());
        }
    }
}

struct MessageVisitor(String);

impl Visit for MessageVisitor {
    fn record_debug(&mut self, field: &Field, value: &dyn std::fmt::Debug) {
        if field.name() == "message" {
            self.0.insert_str(0, &format!("{value:?}"));
        } else {
            self.0.push_str(&format!(" {}={value:?}", field.name()));
        }
    }
}

impl<S: Subscriber + for<'a> LookupSpan<'a>> Layer<S> for NodeLogLayer {
    fn on_new_span(&self, attrs: &Attributes<'_>, id: &Id, ctx: Context<'_, S>) {
        if attrs.metadata().name() != NODE_SPAN {
            return;
        }
        let mut visitor = LogPathVisitor(None);
        attrs.record(&mut visitor);
        if let (Some(path), Some(span)) = (visitor.0, ctx.span(id)) {
            if let Ok(log) = NodeLog::open(Path::new(&path)) {
                span.extensions_mut().insert(log);
            }
        }
    }

    fn on_event(&self, event: &Event<'_>, ctx: Context<'_, S>) {
        let Some(scope) = ctx.event_scope(event) else {
            return;
        };
        for span in scope {
            if let Some(log) = span.extensions().get::<NodeLog>() {
                let mut visitor = MessageVisitor(String::new());
                event.record(&mut visitor);
                log.line(event.metadata().level().as_str(), &visitor.0);
                return;
            }
        }
    }
}
