// rice_client: send one frame folder to a RICE service over gRPC (rice.v1.Refiner/RefineStream),
// with a deadline, and write the refined labels PNG.
//
// A frame folder is the project's frame format: rgb.png (or rgb.jpg), depth.png (uint16,
// metres = value × depth_scale), initial.png (uint16 instance ids, 0 = background) and meta.json
// ({"intrinsics": {"fx", "fy", "cx", "cy"}, "depth_scale": 0.001}). The images travel as the PNG
// bytes they are on disk (the service decodes them), and the labels come back as a uint16 PNG that
// is written as is: nothing here decodes an image.
//
// A frame that the service cannot take now (RESOURCE_EXHAUSTED: queue full or out of memory;
// UNAVAILABLE: no healthy worker, draining) comes back with a retry hint: in a RefineStream, the
// response's `error.retry_after_s`; as a call status, the `retry-after-ms` trailing metadata. The
// client waits that long and sends the frame again, up to --retries times.
//
// Exit status: 0 refined, 1 usage or file error, 2 refused (bad input, wrong key), 3 failed
// (deadline, server or connection), 4 still busy after the retries.

#include <algorithm>
#include <chrono>
#include <cstdio>
#include <cstdlib>
#include <fstream>
#include <iostream>
#include <map>
#include <sstream>
#include <string>
#include <thread>
#include <vector>

#include <grpcpp/grpcpp.h>
#include <nlohmann/json.hpp>

#include "rice/v1/refiner.grpc.pb.h"

namespace {

using json = nlohmann::json;

const char* kUsage =
    "usage: rice_client --frame DIR [--target HOST:PORT] [--out labels.png] [--initial PNG]\n"
    "                   [--deadline-ms MS] [--seed N] [--iterations K] [--branch B]\n"
    "                   [--threshold T] [--use-sgs true|false] [--max-nodes N] [--max-edges N]\n"
    "                   [--api-key KEY] [--retries N] [--request-id ID]\n"
    "  --target       the service's gRPC address (default 127.0.0.1:50051)\n"
    "  --frame        a frame folder: rgb.png, depth.png, initial.png, meta.json\n"
    "  --initial      the initial segmentation PNG (default DIR/initial.png)\n"
    "  --out          where to write the refined labels PNG (default refined.png)\n"
    "  --deadline-ms  the gRPC deadline of each try (default 10000); the service returns its\n"
    "                 best graph so far, flagged partial, when it runs out while refining\n"
    "  --retries      tries after a RESOURCE_EXHAUSTED / UNAVAILABLE answer (default 5)\n"
    "  --api-key      sent as x-api-key metadata (default: $RICE_API_KEY)\n";

struct Options {
  std::string target = "127.0.0.1:50051";
  std::string frame;
  std::string initial;
  std::string out = "refined.png";
  std::string api_key;
  std::string request_id;
  double deadline_ms = 10000;
  int retries = 5;
  long long seed = -1, iterations = -1, branch = -1, max_nodes = -1, max_edges = -1;
  double threshold = -1;  // < 0: the model's calibrated value
  int use_sgs = -1;       // -1: the default (true)
};

[[noreturn]] void usage(const std::string& why) {
  std::cerr << "rice_client: " << why << "\n" << kUsage;
  std::exit(1);
}

Options parse(int argc, char** argv) {
  Options o;
  if (const char* k = std::getenv("RICE_API_KEY")) o.api_key = k;
  for (int i = 1; i < argc; ++i) {
    std::string a = argv[i];
    if (a == "-h" || a == "--help") {
      std::cout << kUsage;
      std::exit(0);
    }
    if (i + 1 >= argc) usage("missing a value after " + a);
    std::string v = argv[++i];
    auto integer = [&](long long& dst) {
      try {
        size_t end = 0;
        dst = std::stoll(v, &end);
        if (end != v.size() || dst < 0) throw std::invalid_argument(v);
      } catch (const std::exception&) {
        usage(a + " needs a non-negative integer, got '" + v + "'");
      }
    };
    if (a == "--target") o.target = v;
    else if (a == "--frame") o.frame = v;
    else if (a == "--initial") o.initial = v;
    else if (a == "--out") o.out = v;
    else if (a == "--api-key") o.api_key = v;
    else if (a == "--request-id") o.request_id = v;
    else if (a == "--deadline-ms") {
      try { o.deadline_ms = std::stod(v); } catch (const std::exception&) { o.deadline_ms = -1; }
      if (!(o.deadline_ms > 0)) usage("--deadline-ms needs a positive number, got '" + v + "'");
    } else if (a == "--threshold") {
      try { o.threshold = std::stod(v); } catch (const std::exception&) { o.threshold = -1; }
      if (!(o.threshold >= 0 && o.threshold <= 1)) usage("--threshold needs a number in [0, 1], got '" + v + "'");
    } else if (a == "--use-sgs") {
      if (v != "true" && v != "false") usage("--use-sgs takes true or false, got '" + v + "'");
      o.use_sgs = v == "true";
    } else if (a == "--retries") {
      long long r;
      integer(r);
      o.retries = static_cast<int>(r);
    } else if (a == "--seed") integer(o.seed);
    else if (a == "--iterations") integer(o.iterations);
    else if (a == "--branch") integer(o.branch);
    else if (a == "--max-nodes") integer(o.max_nodes);
    else if (a == "--max-edges") integer(o.max_edges);
    else usage("unknown option " + a);
  }
  if (o.frame.empty()) usage("--frame is required");
  return o;
}

bool read_file(const std::string& path, std::string* data) {
  std::ifstream f(path, std::ios::binary);
  if (!f) return false;
  std::ostringstream s;
  s << f.rdbuf();
  *data = s.str();
  return true;
}

bool exists(const std::string& path) { return std::ifstream(path).good(); }

[[noreturn]] void fail(int status, const std::string& msg) {
  std::cerr << "rice_client: " << msg << "\n";
  std::exit(status);
}

// The file's bytes as they are; the encoding is left unset, so the service tells PNG from JPEG by the data.
void set_image(rice::v1::Image* img, const std::string& path) {
  std::string data;
  if (!read_file(path, &data)) fail(1, "cannot read " + path);
  img->set_data(std::move(data));
}

rice::v1::RefineRequest build_request(const Options& o) {
  rice::v1::RefineRequest req;
  const std::string dir = o.frame + "/";
  std::string meta_text;
  if (!read_file(dir + "meta.json", &meta_text)) fail(1, "no meta.json in " + o.frame);
  json meta;
  try {
    meta = json::parse(meta_text);
    const json& k = meta.at("intrinsics");
    auto* intr = req.mutable_intrinsics();
    intr->set_fx(k.at("fx").get<double>());
    intr->set_fy(k.at("fy").get<double>());
    intr->set_cx(k.at("cx").get<double>());
    intr->set_cy(k.at("cy").get<double>());
    if (meta.contains("depth_scale")) req.set_depth_scale(meta["depth_scale"].get<double>());
  } catch (const json::exception& e) {
    fail(1, dir + "meta.json: " + e.what() + " (expected {\"intrinsics\": {\"fx\", \"fy\", \"cx\", \"cy\"}, "
                                            "\"depth_scale\"})");
  }
  set_image(req.mutable_rgb(), exists(dir + "rgb.png") || !exists(dir + "rgb.jpg") ? dir + "rgb.png" : dir + "rgb.jpg");
  set_image(req.mutable_depth(), dir + "depth.png");
  set_image(req.mutable_initial(), o.initial.empty() ? dir + "initial.png" : o.initial);
  if (!o.request_id.empty()) req.set_request_id(o.request_id);
  if (o.seed >= 0) req.set_seed(static_cast<uint64_t>(o.seed));
  if (o.iterations >= 0) req.mutable_tree()->set_iterations(static_cast<uint32_t>(o.iterations));
  if (o.branch >= 0) req.mutable_tree()->set_branch(static_cast<uint32_t>(o.branch));
  if (o.threshold >= 0) req.mutable_tree()->set_threshold(o.threshold);
  if (o.use_sgs >= 0) req.mutable_tree()->set_use_sgs(o.use_sgs == 1);
  if (o.max_nodes >= 0) req.mutable_budget()->set_max_nodes(static_cast<uint32_t>(o.max_nodes));
  if (o.max_edges >= 0) req.mutable_budget()->set_max_edges(static_cast<uint32_t>(o.max_edges));
  req.mutable_outputs()->add_include(rice::v1::LABELS);
  return req;
}

std::string code_name(grpc::StatusCode c) {
  static const std::map<int, std::string> names = {
      {grpc::OK, "OK"}, {grpc::CANCELLED, "CANCELLED"}, {grpc::UNKNOWN, "UNKNOWN"},
      {grpc::INVALID_ARGUMENT, "INVALID_ARGUMENT"}, {grpc::DEADLINE_EXCEEDED, "DEADLINE_EXCEEDED"},
      {grpc::NOT_FOUND, "NOT_FOUND"}, {grpc::ALREADY_EXISTS, "ALREADY_EXISTS"},
      {grpc::PERMISSION_DENIED, "PERMISSION_DENIED"}, {grpc::RESOURCE_EXHAUSTED, "RESOURCE_EXHAUSTED"},
      {grpc::FAILED_PRECONDITION, "FAILED_PRECONDITION"}, {grpc::ABORTED, "ABORTED"},
      {grpc::OUT_OF_RANGE, "OUT_OF_RANGE"}, {grpc::UNIMPLEMENTED, "UNIMPLEMENTED"}, {grpc::INTERNAL, "INTERNAL"},
      {grpc::UNAVAILABLE, "UNAVAILABLE"}, {grpc::DATA_LOSS, "DATA_LOSS"}, {grpc::UNAUTHENTICATED, "UNAUTHENTICATED"}};
  auto it = names.find(static_cast<int>(c));
  return it == names.end() ? std::to_string(static_cast<int>(c)) : it->second;
}

bool retryable(const std::string& code) { return code == "RESOURCE_EXHAUSTED" || code == "UNAVAILABLE"; }

// One try: the outcome of sending the frame on a fresh stream.
struct Outcome {
  bool ok = false;
  rice::v1::RefineResponse response;
  std::string code, message, field;
  double retry_after_s = 0;  // the service's hint; 0 = none
};

Outcome send(rice::v1::Refiner::Stub& stub, const rice::v1::RefineRequest& req, const Options& o) {
  Outcome out;
  grpc::ClientContext ctx;
  ctx.set_deadline(std::chrono::system_clock::now() +
                   std::chrono::microseconds(static_cast<long long>(o.deadline_ms * 1000)));
  if (!o.api_key.empty()) ctx.AddMetadata("x-api-key", o.api_key);
  auto stream = stub.RefineStream(&ctx);
  bool got = stream->Write(req) && stream->WritesDone() && stream->Read(&out.response);
  // drain: a well-behaved server sends exactly one response for our one frame
  rice::v1::RefineResponse extra;
  while (got && stream->Read(&extra)) {
  }
  grpc::Status st = stream->Finish();
  if (!st.ok()) {  // a stream-level problem: authentication, shutdown, deadline, connection
    out.code = code_name(st.error_code());
    out.message = st.error_message();
    const auto& md = ctx.GetServerTrailingMetadata();
    for (const auto& [key, value] : md) {
      std::string k(key.data(), key.size()), v(value.data(), value.size());
      if (k == "retry-after-ms") out.retry_after_s = std::atof(v.c_str()) / 1000.0;
      if (k == "rice-error-field") out.field = v;
    }
    return out;
  }
  if (!got) {
    out.code = "UNKNOWN";
    out.message = "the stream ended without a response";
    return out;
  }
  if (out.response.has_error()) {  // this frame failed; the stream itself was fine
    const auto& e = out.response.error();
    out.code = e.code();
    out.message = e.message();
    out.field = e.field();
    out.retry_after_s = e.retry_after_s();
    return out;
  }
  out.ok = true;
  return out;
}

json summary(const rice::v1::RefineResponse& r, const Options& o, int tries) {
  json objects = json::array();
  for (const auto& ob : r.objects()) {
    objects.push_back({{"id", ob.id()}, {"area", ob.area()},
                       {"bbox", std::vector<uint32_t>(ob.bbox().begin(), ob.bbox().end())},
                       {"confidence", ob.confidence()}, {"op", ob.op()}});
  }
  const auto& s = r.stats();
  json stats = {{"graphs", s.graphs()}, {"nodes", s.nodes()}, {"edges", s.edges()},
                {"expansions", s.expansions()}, {"accepted", s.accepted()}, {"rejected", s.rejected()},
                {"failed", s.failed()}, {"leaves", s.leaves()}, {"depth", s.depth()},
                {"budget_exhausted", s.budget_exhausted()}, {"cache_hits", s.cache_hits()},
                {"cache_misses", s.cache_misses()}};
  std::map<std::string, double> timings(r.timings().begin(), r.timings().end());  // sorted
  return {{"request_id", r.request_id()}, {"out", o.out}, {"width", r.width()}, {"height", r.height()},
          {"num_objects", r.num_objects()}, {"score", r.score()}, {"partial", r.partial()},
          {"model_version", r.model_version()}, {"tries", tries}, {"objects", objects}, {"stats", stats},
          {"timings", timings}, {"notes", std::vector<std::string>(r.notes().begin(), r.notes().end())}};
}

void print(const json& s) {
  std::printf("%s: %u objects, score %.3f, %ux%u, partial %s, model %s, %d %s\n",
              s["request_id"].get<std::string>().c_str(), s["num_objects"].get<unsigned>(),
              s["score"].get<double>(), s["width"].get<unsigned>(), s["height"].get<unsigned>(),
              s["partial"].get<bool>() ? "yes" : "no", s["model_version"].get<std::string>().c_str(),
              s["tries"].get<int>(), s["tries"].get<int>() == 1 ? "try" : "tries");
  std::printf("  %5s %8s %10s  %s\n", "id", "area", "confidence", "op");
  for (const auto& ob : s["objects"]) {
    std::printf("  %5u %8u %10.2f  %s\n", ob["id"].get<unsigned>(), ob["area"].get<unsigned>(),
                ob["confidence"].get<double>(), ob["op"].get<std::string>().c_str());
  }
  const auto& st = s["stats"];
  std::printf("  tree: %u graphs, %u nodes, %u edges, %u expansions (%u accepted, %u rejected, %u failed), "
              "%u leaves, depth %u%s\n",
              st["graphs"].get<unsigned>(), st["nodes"].get<unsigned>(), st["edges"].get<unsigned>(),
              st["expansions"].get<unsigned>(), st["accepted"].get<unsigned>(), st["rejected"].get<unsigned>(),
              st["failed"].get<unsigned>(), st["leaves"].get<unsigned>(), st["depth"].get<unsigned>(),
              st["budget_exhausted"].get<bool>() ? ", budget exhausted" : "");
  std::printf("  timings:");
  for (const auto& [k, v] : s["timings"].items()) std::printf(" %s %.3f s", k.c_str(), v.get<double>());
  std::printf("\n");
  for (const auto& n : s["notes"]) std::printf("  note: %s\n", n.get<std::string>().c_str());
  std::printf("wrote %s\n", s["out"].get<std::string>().c_str());
}

}  // namespace

int main(int argc, char** argv) {
  Options o = parse(argc, argv);
  rice::v1::RefineRequest req = build_request(o);

  grpc::ChannelArguments args;
  args.SetMaxReceiveMessageSize(256 << 20);
  args.SetMaxSendMessageSize(256 << 20);
  auto channel = grpc::CreateCustomChannel(o.target, grpc::InsecureChannelCredentials(), args);
  auto stub = rice::v1::Refiner::NewStub(channel);

  Outcome got;
  int tries = 0;
  for (;;) {
    ++tries;
    got = send(*stub, req, o);
    if (got.ok) break;
    std::string where = got.field.empty() ? "" : " (" + got.field + ")";
    if (!retryable(got.code)) {
      fail(got.code == "INVALID_ARGUMENT" || got.code == "UNAUTHENTICATED" ? 2 : 3,
           "refused: " + got.code + where + ": " + got.message);
    }
    if (tries > o.retries) {
      fail(4, "gave up after " + std::to_string(tries) + " tries: " + got.code + ": " + got.message);
    }
    // the service's hint, or 1 s when it gave none (a proxy's UNAVAILABLE), at most 60 s
    double wait_s = std::min(60.0, got.retry_after_s > 0 ? got.retry_after_s : 1.0);
    std::fprintf(stderr, "rice_client: %s: %s; retrying in %.1f s (retry %d of %d)\n", got.code.c_str(),
                 got.message.c_str(), wait_s, tries, o.retries);
    std::this_thread::sleep_for(std::chrono::milliseconds(static_cast<long long>(wait_s * 1000)));
  }

  const auto& labels = got.response.labels();
  if (labels.encoding() != rice::v1::Image::PNG || labels.data().empty()) fail(3, "the response has no labels PNG");
  std::ofstream f(o.out, std::ios::binary);
  if (!f.write(labels.data().data(), static_cast<std::streamsize>(labels.data().size())) || !(f.flush())) {
    fail(1, "cannot write " + o.out);
  }
  json s = summary(got.response, o, tries);
  print(s);
  std::printf("%s\n", s.dump().c_str());  // the last line: the summary as JSON, for scripts
  return 0;
}
