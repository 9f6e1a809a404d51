//! `apf foxglove-plot ws://HOST:PORT --field joints.*.q_rad --out FILE.svg`: a headless
//! Foxglove WebSocket client, written from the published spec (foxglove/ws-protocol v1; it
//! offers the subprotocol as `foxglove.sdk.v1`, the name the Foxglove SDK's server accepts,
//! and as `foxglove.websocket.v1`). It subscribes to one channel of a live bridge (`apf
//! service bridge --foxglove`), collects for a while and draws the chosen fields against
//! time, as the Foxglove app's Plot panel would: for where the app cannot run (a headless lab
//! machine, CI) and as a check of what the live view serves.

use anyhow::{Context as _, bail};
use plotters::prelude::*;
use serde_json::Value;
use std::collections::BTreeMap;
use std::path::PathBuf;
use std::time::{Duration, Instant};
use tungstenite::client::IntoClientRequest as _;

/// Arguments of `apf foxglove-plot`.
#[derive(Debug, clap::Args)]
pub struct FoxglovePlotArgs {
    /// The live view's URL, `ws://127.0.0.1:8765`.
    pub url: String,
    /// The channel's topic.
    #[arg(long, default_value = "/apf/joint_state")]
    pub topic: String,
    /// The fields to plot, dot-separated through the message's JSON; `*` takes every element
    /// of an array (one series each). Repeat or comma-separate for more.
    #[arg(long, value_delimiter = ',', default_value = "joints.*.q_rad")]
    pub field: Vec<String>,
    /// Seconds to collect.
    #[arg(long, default_value_t = 5.0)]
    pub seconds: f64,
    /// Where to write the plot (SVG).
    #[arg(long)]
    pub out: PathBuf,
}

/// The values of `path` in `v` (dot-separated, `*` over arrays), with the concrete paths.
pub fn select(v: &Value, path: &str) -> Vec<(String, f64)> {
    fn walk(v: &Value, parts: &[&str], at: String, out: &mut Vec<(String, f64)>) {
        let Some((first, rest)) = parts.split_first() else {
            if let Some(x) = v.as_f64() {
                out.push((at, x));
            }
            return;
        };
        let join = |k: &str| {
            if at.is_empty() {
                k.to_string()
            } else {
                format!("{at}.{k}")
            }
        };
        match (*first, v) {
            ("*", Value::Array(a)) => {
                for (i, e) in a.iter().enumerate() {
                    walk(e, rest, join(&i.to_string()), out);
                }
            }
            (k, Value::Array(a)) => {
                if let Some(e) = k.parse::<usize>().ok().and_then(|i| a.get(i)) {
                    walk(e, rest, join(k), out);
                }
            }
            (k, Value::Object(o)) => {
                if let Some(e) = o.get(k) {
                    walk(e, rest, join(k), out);
                }
            }
            _ => {}
        }
    }
    let parts: Vec<&str> = path.split('.').filter(|p| !p.is_empty()).collect();
    let mut out = Vec::new();
    walk(v, &parts, String::new(), &mut out);
    out
}

/// Per series: (seconds since the first message, value).
pub type Series = BTreeMap<String, Vec<(f64, f64)>>;

/// Connects, subscribes to `topic` and collects `fields` for `seconds`. Returns the series
/// and the channel's advertised schema name.
pub fn collect(
    url: &str,
    topic: &str,
    fields: &[String],
    seconds: f64,
) -> anyhow::Result<(Series, String)> {
    let mut ws = connect(url)?;
    let mut collection = Collection {
        topic,
        fields,
        series: Series::new(),
        schema_name: None,
        first_ns: None,
    };
    let start = Instant::now();
    let until = start + Duration::from_secs_f64(seconds);
    while Instant::now() < until {
        let Some(msg) = read(&mut ws, url)? else {
            continue;
        };
        match msg {
            tungstenite::Message::Text(t) => collection.advertised(&mut ws, url, t.as_str())?,
            tungstenite::Message::Binary(b) => collection.data(&b),
            _ => {}
        }
    }
    let _ = ws.close(None);
    collection.finish(url, seconds)
}

/// A client's connection to the live view.
type Socket = tungstenite::WebSocket<tungstenite::stream::MaybeTlsStream<std::net::TcpStream>>;

/// Opens the WebSocket to `url`, offering both Foxglove subprotocol names, with a short read
/// timeout so the collection loop sees its deadline.
fn connect(url: &str) -> anyhow::Result<Socket> {
    let mut request = url
        .into_client_request()
        .with_context(|| format!("{url}: not a WebSocket URL"))?;
    request.headers_mut().insert(
        "Sec-WebSocket-Protocol",
        "foxglove.sdk.v1, foxglove.websocket.v1"
            .parse()
            .expect("a valid header"),
    );
    let (mut ws, _) = tungstenite::connect(request).with_context(|| {
        format!("cannot connect to {url} (is a bridge running with --foxglove?)")
    })?;
    if let tungstenite::stream::MaybeTlsStream::Plain(s) = ws.get_mut() {
        s.set_read_timeout(Some(Duration::from_millis(200)))?;
    }
    Ok(ws)
}

/// The next message, `None` when the read timed out before one came.
fn read(ws: &mut Socket, url: &str) -> anyhow::Result<Option<tungstenite::Message>> {
    match ws.read() {
        Ok(m) => Ok(Some(m)),
        Err(tungstenite::Error::Io(e))
            if matches!(
                e.kind(),
                std::io::ErrorKind::WouldBlock | std::io::ErrorKind::TimedOut
            ) =>
        {
            Ok(None)
        }
        Err(e) => bail!("{url}: {e}"),
    }
}

/// What one collection has gathered so far.
struct Collection<'a> {
    /// The channel's topic.
    topic: &'a str,
    /// The field paths to take from each message.
    fields: &'a [String],
    /// The values so far.
    series: Series,
    /// The channel's schema name, once it was advertised (and subscribed to).
    schema_name: Option<String>,
    /// The first message's log time, ns: the series' zero.
    first_ns: Option<u64>,
}

impl Collection<'_> {
    /// A text frame: on the first advertisement of the topic's channel, subscribes to it.
    fn advertised(&mut self, ws: &mut Socket, url: &str, text: &str) -> anyhow::Result<()> {
        let v: Value = serde_json::from_str(text)
            .with_context(|| format!("{url}: a text frame that is not JSON"))?;
        if v["op"] != "advertise" || self.schema_name.is_some() {
            return Ok(());
        }
        let channels = v["channels"].as_array().cloned().unwrap_or_default();
        if let Some(ch) = channels.iter().find(|c| c["topic"] == self.topic) {
            self.schema_name = Some(ch["schemaName"].as_str().unwrap_or("").to_string());
            let sub = serde_json::json!({"op": "subscribe",
                "subscriptions": [{"id": 1, "channelId": ch["id"]}]});
            ws.send(tungstenite::Message::Text(sub.to_string().into()))?;
        }
        Ok(())
    }

    /// A binary frame: a message's fields, at its log time since the first message's; frames
    /// that are not message data with a JSON payload are skipped.
    fn data(&mut self, b: &[u8]) {
        // MessageData: opcode 1, u32 subscription id, u64 log time (ns), payload.
        if b.len() < 13 || b[0] != 1 {
            return;
        }
        let t_ns = u64::from_le_bytes(b[5..13].try_into().expect("8 bytes"));
        let Ok(v) = serde_json::from_slice::<Value>(&b[13..]) else {
            return;
        };
        let t0 = *self.first_ns.get_or_insert(t_ns);
        let t = t_ns.saturating_sub(t0) as f64 / 1e9;
        for f in self.fields {
            for (name, x) in select(&v, f) {
                self.series.entry(name).or_default().push((t, x));
            }
        }
    }

    /// The series and the schema name; an error when the channel was never advertised or no
    /// message had the fields.
    fn finish(self, url: &str, seconds: f64) -> anyhow::Result<(Series, String)> {
        let (topic, fields) = (self.topic, self.fields);
        let Some(schema_name) = self.schema_name else {
            bail!("{url} advertised no channel {topic} within {seconds} s");
        };
        if self.series.is_empty() {
            bail!(
                "{topic} ({schema_name}): no message with {} within {seconds} s",
                fields.join(", ")
            );
        }
        Ok((self.series, schema_name))
    }
}

/// `apf foxglove-plot`.
pub fn run(args: &FoxglovePlotArgs) -> anyhow::Result<()> {
    if !(args.seconds.is_finite() && args.seconds > 0.0 && args.seconds <= 3600.0) {
        bail!("--seconds {} must be within (0, 3600]", args.seconds);
    }
    let (series, schema) = collect(&args.url, &args.topic, &args.field, args.seconds)?;
    draw(
        &series,
        &format!("{} ({schema}) live from {}", args.topic, args.url),
        &args.field.join(", "),
        &args.out,
    )?;
    let n: usize = series.values().map(Vec::len).sum();
    println!(
        "apf foxglove-plot: {} series, {n} points over {:.1} s -> {}",
        series.len(),
        args.seconds,
        args.out.display()
    );
    Ok(())
}

/// Draws the series against time (SVG).
pub fn draw(
    series: &Series,
    title: &str,
    y_label: &str,
    out: &std::path::Path,
) -> anyhow::Result<()> {
    let points = series.values().flatten();
    let (mut t_max, mut lo, mut hi) = (0.0f64, f64::INFINITY, f64::NEG_INFINITY);
    for &(t, x) in points {
        t_max = t_max.max(t);
        lo = lo.min(x);
        hi = hi.max(x);
    }
    let pad = ((hi - lo) * 0.05).max(1e-3);
    let root = SVGBackend::new(out, (1000, 520)).into_drawing_area();
    root.fill(&WHITE).map_err(|e| anyhow::anyhow!("{e}"))?;
    let mut chart = ChartBuilder::on(&root)
        .caption(title, ("sans-serif", 18))
        .margin(12)
        .x_label_area_size(40)
        .y_label_area_size(60)
        .build_cartesian_2d(0.0..t_max.max(1e-3), (lo - pad)..(hi + pad))
        .map_err(|e| anyhow::anyhow!("{e}"))?;
    chart
        .configure_mesh()
        .x_desc("log time since the first message, s")
        .y_desc(y_label)
        .draw()
        .map_err(|e| anyhow::anyhow!("{e}"))?;
    for (i, (name, pts)) in series.iter().enumerate() {
        let color = Palette99::pick(i).to_rgba();
        chart
            .draw_series(LineSeries::new(pts.iter().copied(), color.stroke_width(2)))
            .map_err(|e| anyhow::anyhow!("{e}"))?
            .label(name.clone())
            .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 18, y)], color));
    }
    chart
        .configure_series_labels()
        .background_style(WHITE.mix(0.85))
        .border_style(BLACK)
        .draw()
        .map_err(|e| anyhow::anyhow!("{e}"))?;
    root.present()
        .with_context(|| format!("cannot write {}", out.display()))?;
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn fields_select_through_objects_and_arrays() {
        let v = serde_json::json!({"joints": [{"q_rad": 0.5}, {"q_rad": -1.0}], "n": 3});
        assert_eq!(
            select(&v, "joints.*.q_rad"),
            [
                ("joints.0.q_rad".to_string(), 0.5),
                ("joints.1.q_rad".to_string(), -1.0)
            ]
        );
        assert_eq!(
            select(&v, "joints.1.q_rad"),
            [("joints.1.q_rad".to_string(), -1.0)]
        );
        assert_eq!(select(&v, "n"), [("n".to_string(), 3.0)]);
        assert!(select(&v, "joints.*.missing").is_empty());
    }
}
