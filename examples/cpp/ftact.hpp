// ftact::Engine: a small header-only RAII wrapper over the C ABI (ftact.h). Failures throw
// ftact::Error, which carries the FTACT_* status and the library's message.
#pragma once

#include <cstdint>
#include <stdexcept>
#include <string>
#include <string_view>
#include <utility>
#include <vector>

#include "ftact.h"

namespace ftact {

class Error : public std::runtime_error {
public:
    Error(int32_t status, const std::string &what) : std::runtime_error(what), status_(status) {}
    int32_t status() const noexcept { return status_; }

private:
    int32_t status_;
};

inline void check(int32_t status, const char *call) {
    if (status != FTACT_OK)
        throw Error(status, std::string(call) + ": " + ftact_status_string(status) + ": " + ftact_last_error(nullptr));
}

/// What an act or step reports besides its outputs.
struct ActInfo {
    uint64_t plan_seq = 0;
    float plan_age_ms = 0, plan_ms = 0, act_ms = 0;
};

/// Output buffers sized for a model.
struct Outputs {
    std::vector<float> waypoints, actions;
};

class Engine {
public:
    explicit Engine(const std::string &model_dir, const ftact_options *options = nullptr) {
        check(ftact_open(model_dir.c_str(), options, &e_), "ftact_open");
        info_.struct_size = sizeof info_;
        check(ftact_info(e_, &info_), "ftact_info");
    }
    ~Engine() { ftact_close(e_); }
    Engine(const Engine &) = delete;
    Engine &operator=(const Engine &) = delete;
    Engine(Engine &&o) noexcept : e_(std::exchange(o.e_, nullptr)), info_(o.info_) {}
    Engine &operator=(Engine &&o) noexcept {
        if (this != &o) {
            ftact_close(e_);
            e_ = std::exchange(o.e_, nullptr);
            info_ = o.info_;
        }
        return *this;
    }

    const ftact_model_info &info() const noexcept { return info_; }
    ftact_engine *get() const noexcept { return e_; }

    Outputs make_outputs() const {
        return Outputs{std::vector<float>(size_t(info_.spatial_tokens) * 6),
                       std::vector<float>(size_t(info_.horizon) * info_.action_dim)};
    }

    void set_instruction(const std::vector<int64_t> &ids) {
        check(ftact_set_instruction_ids(e_, ids.data(), ids.size()), "ftact_set_instruction_ids");
    }
    /// The instruction as UTF-8 text (needs the model directory's tokenizer.json); allocates
    /// nothing in the library on success.
    void set_instruction(std::string_view text) {
        check(ftact_set_instruction(e_, text.data(), text.size()), "ftact_set_instruction");
    }
    /// Vision + VLM + plan (the planner thread).
    void plan(const ftact_observation &obs) { check(ftact_plan(e_, &obs), "ftact_plan"); }
    /// An action chunk on the newest plan (the control thread); allocates nothing.
    ActInfo act(const ftact_observation &obs, Outputs &out) { return run(ftact_act, "ftact_act", obs, out); }
    /// Plan, then act on it.
    ActInfo step(const ftact_observation &obs, Outputs &out) { return run(ftact_step, "ftact_step", obs, out); }

private:
    using Fn = int32_t (*)(ftact_engine *, const ftact_observation *, ftact_step_output *);
    ActInfo run(Fn fn, const char *name, const ftact_observation &obs, Outputs &out) {
        ftact_step_output o{};
        o.struct_size = sizeof o;
        o.waypoints = out.waypoints.data();
        o.waypoints_capacity = out.waypoints.size();
        o.actions = out.actions.empty() ? nullptr : out.actions.data();
        o.actions_capacity = out.actions.size();
        check(fn(e_, &obs, &o), name);
        return ActInfo{o.plan_seq, o.plan_age_ms, o.plan_ms, o.act_ms};
    }

    ftact_engine *e_ = nullptr;
    ftact_model_info info_{};
};

/// An observation with struct_size set and everything else empty.
inline ftact_observation observation() {
    ftact_observation o{};
    o.struct_size = sizeof o;
    return o;
}

}  // namespace ftact
